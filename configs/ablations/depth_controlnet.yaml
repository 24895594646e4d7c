# Ablation: a depth ControlNet on the rendered inverse depth instead of the normal map.
model:
  controlnet: lllyasviel/control_v11f1p_sd15_depth
  condition: depth
guidance:
  mode: vsd
  phi: base
  camera_encoder: train
  cfg: 1.0
