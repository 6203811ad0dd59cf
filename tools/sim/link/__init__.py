"""tools/sim/link"""
