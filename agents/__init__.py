"""Dreamer-style fine-tuning on the pre-trained DRP models (Algorithm 2)."""

import drp_envs  # noqa: F401  (registers the DRP/* ids)
