# Ablation: full.yaml with classifier-free guidance 7.5 on the personalised score eps_psi
# (a conditional and an unconditional pass: eps_u + 7.5 (eps_c - eps_u)). eps_phi, the generic
# branch that tracks the renders, stays at one conditional pass with the camera (cfg_phi 1, as
# ProlificDreamer's VSD): the row asks what strong guidance of the personalised prior does.
# (Were cfg_phi set above 1, its unconditional pass would see neither prompt nor camera.)
# Stable Diffusion only: needs --model.
model:
  backend: diffusers
texture:
  kind: hashgrid
guidance:
  mode: vsd
  phi: base
  camera_encoder: train
  cfg: 7.5
  cfg_phi: 1.0
