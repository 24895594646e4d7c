# Ablation: SDS (the noise replaces eps_phi) with guidance scale 1.
guidance:
  mode: sds
  cfg: 1.0
