"""tools/sim/sensors"""
