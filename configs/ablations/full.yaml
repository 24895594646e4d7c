# The paper's method (TextureDreamer, Table 3 "Ours"): PGSD = VSD without LoRA, eps_phi is the
# ORIGINAL model + the normal ControlNet + a trained camera encoder, CFG 1.
model:
  controlnet: lllyasviel/control_v11p_sd15_normalbae
  condition: normal
guidance:
  mode: vsd
  phi: base
  camera_encoder: train
  lora: false
  cfg: 1.0
