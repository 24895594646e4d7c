# Ablation: the camera encoder is never trained (its output stays at zero).
guidance:
  mode: vsd
  phi: base
  camera_encoder: frozen
  cfg: 1.0
