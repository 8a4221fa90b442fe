"""minmpc.sim"""
