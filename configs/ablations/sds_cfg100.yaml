# Ablation: full.yaml with SDS at DreamFusion's guidance scale 100 on eps_psi (a conditional
# and an unconditional pass: eps_u + 100 (eps_c - eps_u)); the noise replaces eps_phi.
# Stable Diffusion only: needs --model.
model:
  backend: diffusers
texture:
  kind: hashgrid
guidance:
  mode: sds
  cfg: 100.0
