# The tiny backend with SDS instead of VSD: eps_phi is replaced by the noise (no copy of the
# prior is fine-tuned on the renders). Compare with the default (VSD) on your photos.
model:
  backend: tiny
guidance:
  mode: sds
