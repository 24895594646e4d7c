# Ablation ("w/o rho updated"): full.yaml with a camera encoder that exists but is never
# trained: rho keeps its random initialisation (torch's default for both layers, non-zero)
# and adds that fixed offset to eps_phi's time embedding. (A trained rho starts at zero; a
# zero rho never updated would be no rho at all.) Stable Diffusion only: needs --model.
model:
  backend: diffusers
texture:
  kind: hashgrid
guidance:
  mode: vsd
  phi: base
  camera_encoder: frozen
  cfg: 1.0
