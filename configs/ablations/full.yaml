# The paper's method (TextureDreamer, Table 3 "Ours"), on Stable Diffusion 1.5: PGSD = VSD
# without LoRA. eps_psi is the DreamBooth UNet; eps_phi the ORIGINAL UNet plus a camera encoder
# rho trained on the renders (lr 1e-4); both see the normal ControlNet; one conditional pass per
# model (CFG 1). The texture is the paper's hash-grid BRDF field: hash encoding at lr 0.01, MLP
# at lr 0.001 (the transfer defaults optimise a bitmap pyramid instead: see the README).
# Every other preset here is this file with its row's one change.
# Stable Diffusion only: run with --model ID|DIR (without it and without SD in the Hugging Face
# cache the run stops with a one-line error naming --model).
model:
  backend: diffusers
  controlnet: lllyasviel/control_v11p_sd15_normalbae
  condition: normal
texture:
  kind: hashgrid
hashgrid:
  lr_encoding: 0.01
  lr_mlp: 0.001
guidance:
  mode: vsd
  phi: base
  camera_encoder: train
  lora: false
  cfg: 1.0
  cfg_phi: 1.0
