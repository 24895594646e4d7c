# Ablation: eps_phi built on the personalised (DreamBooth) UNet instead of the original one.
guidance:
  mode: vsd
  phi: personalized
  camera_encoder: train
  cfg: 1.0
