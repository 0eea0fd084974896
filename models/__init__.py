"""posepoison.models"""

# the pose network kinds (train-pose --model, run-experiment `models`); torch-free so configs parse without it
MODELS = ("pvnet", "densefusion", "posediffusion")
SEGMENTATION = "segmentation"  # the learnt mask's run kind (train-pose --model segmentation)
MASK_MODELS = ("densefusion", "posediffusion")  # take a mask (oracle mask_visib or a learnt one); PVNet segments itself
