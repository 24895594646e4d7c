"""Texture parameterisations (bitmap pyramid), texel baking and seam dilation."""
