"""tools/sim/fc"""
