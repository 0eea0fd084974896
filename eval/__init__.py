"""posepoison.eval"""
