"""models/icnn"""
