"""models/control"""
