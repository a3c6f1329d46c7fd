"""Pre-trained parts of DRP: Dual-Attention Encoder, latent dynamics, video data, pre-training.

::

    from drp_models import load_pretrained
    model = load_pretrained("drp-small-sim")              # DRPModel: DAE + MAE decoder + dynamics
    dae = load_pretrained("drp-small-sim", component="dae")
"""

from drp_models.config import DAEConfig, ImageConfig, ModelConfig, RSSMConfig, get_preset
from drp_models.dae import DualAttentionEncoder
from drp_models.latent_dynamics import LatentDynamicsModel
from drp_models.mae import MotionMAE
from drp_models.model import DRPModel
from drp_models.pretrain import pretrain
from drp_models.pretrain_config import PretrainConfig
from drp_models.pretrained import (
    PretrainedInfo,
    load_pretrained,
    read_pretrained,
    save_pretrained,
    shipped_names,
)
from drp_models.rssm import RSSM, RSSMState
from drp_models.runtime.run_folder import RunLogger

__all__ = [
    "DAEConfig",
    "DRPModel",
    "DualAttentionEncoder",
    "ImageConfig",
    "LatentDynamicsModel",
    "ModelConfig",
    "MotionMAE",
    "PretrainConfig",
    "PretrainedInfo",
    "RSSM",
    "RSSMConfig",
    "RSSMState",
    "RunLogger",
    "get_preset",
    "load_pretrained",
    "pretrain",
    "read_pretrained",
    "save_pretrained",
    "shipped_names",
]
