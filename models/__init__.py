"""posepoison.models"""

# the pose network kinds (train-pose --model, run-experiment `models`); torch-free so configs parse without it
MODELS = ("pvnet", "densefusion", "posediffusion")
