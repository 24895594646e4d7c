# Ablation: no geometry conditioning (both models see only the noisy render).
model:
  controlnet: none
guidance:
  mode: vsd
  phi: base
  camera_encoder: train
  cfg: 1.0
