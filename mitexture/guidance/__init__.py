"""Guidance: the denoisers behind score distillation (Stable Diffusion + ControlNet through
diffusers), their loading, and the PGSD pieces that sit on them (camera encoder, prompts, LoRA).

Nothing heavy is imported here: torch, diffusers and transformers load only inside the
submodules that need them, so ``import mitexture.guidance`` stays instant.
"""
