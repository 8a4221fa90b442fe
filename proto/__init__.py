"""minmpc.proto"""
