"""minmpc.service"""
