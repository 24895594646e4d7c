# Ablation: full.yaml with SDS instead of VSD: the noise replaces eps_phi (no camera encoder),
# eps_psi at guidance scale 1 (one conditional pass). Stable Diffusion only: needs --model.
# The tiny backend's SDS, which means the same thing there, is configs/tiny_sds.yaml.
model:
  backend: diffusers
texture:
  kind: hashgrid
guidance:
  mode: sds
  cfg: 1.0
