"""The pipeline's stages, one module each, from photos to the ranked debris list."""
