"""models/room"""
