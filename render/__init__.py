"""posepoison.render"""
