# Ablation: full.yaml with eps_phi built on the personalised (DreamBooth) UNet instead of the
# original one: until rho has learnt something eps_phi equals eps_psi and the gradient is zero.
# Stable Diffusion only: needs --model (the tiny backend has no original model beside its
# prior).
model:
  backend: diffusers
texture:
  kind: hashgrid
guidance:
  mode: vsd
  phi: personalized
  camera_encoder: train
  cfg: 1.0
