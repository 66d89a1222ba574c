"""service/simroom"""
