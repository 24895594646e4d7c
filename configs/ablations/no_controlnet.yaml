# Ablation: full.yaml without geometry conditioning: no ControlNet, both models see only the
# noisy render. Stable Diffusion only: needs --model.
model:
  backend: diffusers
  controlnet: none
texture:
  kind: hashgrid
guidance:
  mode: vsd
  phi: base
  camera_encoder: train
  cfg: 1.0
