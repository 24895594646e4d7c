# Ablation: VSD as ProlificDreamer: a LoRA in eps_phi's attention, trained on the renders
# together with the camera encoder.
guidance:
  mode: vsd
  phi: base
  camera_encoder: train
  lora: true
  lora_rank: 4
  cfg: 1.0
