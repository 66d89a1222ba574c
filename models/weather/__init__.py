"""models/weather"""
