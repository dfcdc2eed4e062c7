"""The diagnostic decoder: frozen patch features -> images (analysis only, never in the policy).

One decoder per vision encoder, resolution and views, cached and shared by every run
(:mod:`decoders.cache`); :func:`load_decoder` / :func:`open_decoder` give a run the decoder it uses.
"""

from decoders.cache import DecoderChoice, DecoderKey, find_decoder
from decoders.measure import HOLDOUT_EVERY
from decoders.model import FeatureDecoder, images_to_tensor, reconstruction_loss, ssim, tensor_to_images
from decoders.sessions import CacheUnavailable, train_cached_decoder
from decoders.train import DecoderTraining, LoadedDecoder, load_decoder, open_decoder, train_decoder

__all__ = [
    "HOLDOUT_EVERY",
    "CacheUnavailable",
    "DecoderChoice",
    "DecoderKey",
    "DecoderTraining",
    "FeatureDecoder",
    "LoadedDecoder",
    "find_decoder",
    "images_to_tensor",
    "load_decoder",
    "open_decoder",
    "reconstruction_loss",
    "ssim",
    "tensor_to_images",
    "train_cached_decoder",
    "train_decoder",
]
