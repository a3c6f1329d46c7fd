"""Pre-trained parts of DRP: Dual-Attention Encoder, latent dynamics model, video data, pre-training."""
