"""tools/sim"""
