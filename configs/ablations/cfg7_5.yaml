# Ablation: PGSD with classifier-free guidance 7.5 (conditional + unconditional passes).
guidance:
  mode: vsd
  phi: base
  camera_encoder: train
  cfg: 7.5
