# Ablation: SDS with DreamFusion's guidance scale 100 (adds the unconditional pass).
guidance:
  mode: sds
  cfg: 100.0
