"""Frozen vision and text encoders behind one registry, and the on-disk feature cache.

Paper Sec. 3.3 ("Input representation"): each view is encoded by a frozen vision encoder and
the patch features of all views are concatenated (N = views x patches); Sec. 3.4: instructions
are encoded by a frozen text encoder. Nothing is downloaded at run time: Hugging Face access
is forced offline here and every checkpoint is loaded with ``local_files_only=True``.
"""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from eva_lab.encoders.cache import encode, encode_features, encode_run  # noqa: E402
from eva_lab.encoders.feature_cache import FeatureCache  # noqa: E402
from eva_lab.encoders.registry import available_encoders, text_encoder, vision_encoder  # noqa: E402
from eva_lab.encoders.text import TextEncoder  # noqa: E402
from eva_lab.encoders.vision import VisionEncoder, encode_views  # noqa: E402

__all__ = [
    "FeatureCache",
    "TextEncoder",
    "VisionEncoder",
    "available_encoders",
    "encode",
    "encode_features",
    "encode_run",
    "encode_views",
    "text_encoder",
    "vision_encoder",
]
