"""The diagnostic decoder: frozen patch features -> images (analysis only, never in the policy)."""

from decoders.model import FeatureDecoder, images_to_tensor, reconstruction_loss, tensor_to_images
from decoders.train import HOLDOUT_EVERY, DecoderTraining, load_decoder, train_decoder

__all__ = [
    "HOLDOUT_EVERY",
    "DecoderTraining",
    "FeatureDecoder",
    "images_to_tensor",
    "load_decoder",
    "reconstruction_loss",
    "tensor_to_images",
    "train_decoder",
]
