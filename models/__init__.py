"""posepoison.models"""
