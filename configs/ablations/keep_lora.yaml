# Ablation: full.yaml with VSD as ProlificDreamer's: a rank-4 LoRA in eps_phi's attention,
# trained on the renders together with the camera encoder. Stable Diffusion only: needs
# --model.
model:
  backend: diffusers
texture:
  kind: hashgrid
guidance:
  mode: vsd
  phi: base
  camera_encoder: train
  lora: true
  lora_rank: 4
  cfg: 1.0
