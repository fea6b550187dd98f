"""Batched inference over dataset samples: detections in dataset pixels with their sigmas.

Used by validation during training (and by ``fusion eval``). Detections come
back per sample as (N, 10) numpy arrays with the columns of
:data:`fusion_train.decode.DETECTION_COLUMNS`, boxes mapped back through the
letterbox into the dataset image (edge coordinates: the left image edge is
x = 0), ground truth as (M, 5) ``class, x0, y0, x1, y1`` in the same frame.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from fusion_train.data import DetectionDataset
from fusion_train.decode import decode, postprocess
from fusion_train.model import GaussianYOLOv3


def autocast(device: torch.device, enabled: bool) -> torch.autocast:
    """Mixed precision: bf16 on CPU, fp16 on CUDA (bf16 where the GPU has it)."""
    if device.type == "cuda":
        dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    else:
        dtype = torch.bfloat16
    return torch.autocast(device.type, dtype=dtype, enabled=enabled)


@torch.no_grad()
def predict(model: GaussianYOLOv3, data: DetectionDataset, batch: int = 8, conf: float = 0.005, nms: float = 0.45,
            amp: bool = False, workers: int = 0) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Yields ``(index, detections, truths)`` for every sample of ``data`` (which must not augment)."""
    device = next(model.parameters()).device
    loader = torch.utils.data.DataLoader(data, batch_size=batch, shuffle=False, num_workers=workers,
                                         collate_fn=_collate_eval, pin_memory=device.type == "cuda")
    was_training = model.training
    model.eval()
    try:
        for images, _targets, indices in loader:
            images = images.to(device, non_blocking=True)
            with autocast(device, amp):
                outputs = model(images)
            rows = decode(outputs, model.anchors, model.num_classes)
            for det, index in zip(postprocess(rows, conf, nms), indices):
                det = det.float().cpu().numpy().astype(np.float64)
                lb = data.letterbox(index)
                det[:, :4] = lb.to_image(det[:, :4])
                yield index, det, truths(data, index)
    finally:
        model.train(was_training)


def truths(data: DetectionDataset, index: int) -> np.ndarray:
    """The sample's labelled boxes as read from the dataset (not through the letterbox), edge coordinates."""
    boxes = data.ds.boxes(data.rows[index])
    return np.array([[b.cls, b.x0 + 0.5, b.y0 + 0.5, b.x1 + 0.5, b.y1 + 0.5] for b in boxes]).reshape(-1, 5)


def _collate_eval(batch: list) -> tuple[torch.Tensor, list[torch.Tensor], list[int]]:
    return torch.stack([b[0] for b in batch]), [b[1] for b in batch], [b[2] for b in batch]
