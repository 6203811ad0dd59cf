"""tools/sim/vehicle"""
