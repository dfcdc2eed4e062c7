"""Loading frozen Hugging Face encoders from local folders, quietly and without the network."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def from_local_folder(cls: Any, folder: Path, **kwargs: Any) -> Any:
    """``cls.from_pretrained(folder, local_files_only=True, **kwargs)`` without transformers' progress bar.

    The "Loading weights" bar is noise for a frozen encoder loaded in every worker, evaluation
    and dashboard session; it is switched off for this call and restored afterwards.
    """
    from transformers.utils import logging

    was_enabled = logging.is_progress_bar_enabled()
    logging.disable_progress_bar()
    try:
        return cls.from_pretrained(folder, local_files_only=True, **kwargs)
    finally:
        if was_enabled:
            logging.enable_progress_bar()
