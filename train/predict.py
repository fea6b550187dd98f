"""Batched inference over dataset samples: detections in dataset pixels with their sigmas.

Used by validation during training and by ``fusion eval`` (with any model file's runner). Detections come
back per sample as (N, 10) numpy arrays with the columns of
:data:`fusion_train.decode.DETECTION_COLUMNS`, boxes mapped back through the
letterbox into the dataset image (edge coordinates: the left image edge is
x = 0), ground truth as (M, 5) ``class, x0, y0, x1, y1`` in the same frame.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import torch
from fusion_train.data import DetectionDataset
from fusion_train.decode import postprocess
from fusion_train.detectors import detector_of
from torch import nn


def autocast(device: torch.device, enabled: bool) -> torch.autocast:
    """Mixed precision: bf16 on CPU, fp16 on CUDA (bf16 where the GPU has it)."""
    if device.type == "cuda":
        dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    else:
        dtype = torch.bfloat16
    return torch.autocast(device.type, dtype=dtype, enabled=enabled)


def model_rows(model: nn.Module, amp: bool = False) -> Callable[[torch.Tensor], torch.Tensor]:
    """The decoded-rows function of a model in eval mode (what :func:`predict` runs), decoded by its architecture."""
    device = next(model.parameters()).device
    detector = detector_of(model)

    def rows(images: torch.Tensor) -> torch.Tensor:
        with autocast(device, amp):
            outputs = model(images.to(device, non_blocking=True))
        return detector.decode(outputs, model.anchors, model.num_classes)

    return rows


@torch.no_grad()
def predict(rows_of: Callable[[torch.Tensor], torch.Tensor], data: DetectionDataset, batch: int = 8,
            conf: float = 0.005, nms: float = 0.45, workers: int = 0, max_det: int = 300,
            progress: str | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yields ``(index, detections)`` for every sample of ``data`` (which must not augment).

    Args:
        rows_of: images (B, C, H, W) -> decoded rows (B, N, 9 + C): :func:`model_rows`, or a runner of an
            exported model.
        progress: a tqdm bar with this description, or None.
    """
    loader = torch.utils.data.DataLoader(data, batch_size=batch, shuffle=False, num_workers=workers,
                                         collate_fn=_collate_eval)
    if progress is not None:
        from tqdm import tqdm

        loader = tqdm(loader, desc=progress, unit="batch", leave=False, dynamic_ncols=True)
    for images, indices in loader:
        for det, index in zip(postprocess(rows_of(images), conf, nms, max_det), indices, strict=True):
            det = det.float().cpu().numpy().astype(np.float64)
            det[:, :4] = data.letterbox(index).to_image(det[:, :4])
            yield index, det


def truths(data: DetectionDataset, index: int) -> np.ndarray:
    """The sample's labelled boxes as read from the dataset (not through the letterbox), edge coordinates."""
    boxes = data.ds.boxes(data.rows[index])
    return np.array([[b.cls, b.x0 + 0.5, b.y0 + 0.5, b.x1 + 0.5, b.y1 + 0.5] for b in boxes]).reshape(-1, 5)


def _collate_eval(batch: list) -> tuple[torch.Tensor, list[int]]:
    return torch.stack([b[0] for b in batch]), [b[2] for b in batch]
