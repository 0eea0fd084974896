"""posepoison.attack"""
