# Ablation: full.yaml with the depth ControlNet fed the rendered inverse depth (normalised
# over the object, near = bright, background black, as MiDaS's maps) instead of the normal
# ControlNet and map. Stable Diffusion only: needs --model.
model:
  backend: diffusers
  controlnet: lllyasviel/control_v11f1p_sd15_depth
  condition: depth
texture:
  kind: hashgrid
guidance:
  mode: vsd
  phi: base
  camera_encoder: train
  cfg: 1.0
