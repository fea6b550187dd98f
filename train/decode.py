"""From raw head outputs to detections: activations, boxes in input pixels, the Gaussian score and NMS.

Decoded layout, one row per anchor and cell (``decode``), columns:
``cx, cy, w, h`` (input pixels), ``sigma_x, sigma_y, sigma_w, sigma_h``,
objectness, then C class probabilities. The sigmas are the sigmoid outputs of
the network, in (0, 1), as the reference reports them: for x and y they are the
standard deviation of the offset in grid cells, for w and h of the log-size.
They are the localisation uncertainty that the paper's EKF consumes.

Score of a detection of class c (Choi et al., eq. 5):
``objectness * p_c * (1 - mean(sigma_x, sigma_y, sigma_w, sigma_h))``. As in
darknet, one box may yield a detection for several classes. NMS is greedy per
class in plain torch (no torchvision).
"""

from __future__ import annotations

import torch
from fusion_train.model import BOX_VALUES, MASKS, STRIDES

#: Columns of a detection row (``postprocess``).
DETECTION_COLUMNS = ("x0", "y0", "x1", "y1", "score", "class", "sigma_x", "sigma_y", "sigma_w", "sigma_h")


def split_head(raw: torch.Tensor, num_classes: int) -> torch.Tensor:
    """(B, 3 (9 + C), H, W) -> (B, 3, H, W, 9 + C), the reference's channel order kept."""
    b, _, h, w = raw.shape
    return raw.view(b, len(MASKS[0]), BOX_VALUES + num_classes, h, w).permute(0, 1, 3, 4, 2)


def decode(outputs: tuple[torch.Tensor, ...], anchors: torch.Tensor, num_classes: int) -> torch.Tensor:
    """Raw outputs of the three heads -> (B, N, 9 + C) decoded rows (layout in the module docstring).

    Args:
        outputs: head outputs for strides 32, 16, 8.
        anchors: (9, 2) anchor sizes in input pixels.
        num_classes: C.
    """
    rows = []
    if anchors.device != outputs[0].device:  # decided while tracing, so a traced graph holds no device
        anchors = anchors.to(outputs[0].device)
    for raw, mask, stride in zip(outputs, MASKS, STRIDES, strict=True):
        p = split_head(raw.float(), num_classes)
        # cell indices and anchors built from the input tensor, not from device or size constants, so a
        # traced (TorchScript) or exported graph runs on any device and at any input size
        ones = torch.ones_like(p[0, 0, :, :, 0])
        gy, gx = ones.cumsum(0) - 1, ones.cumsum(1) - 1
        anchor = anchors[mask[0]:mask[-1] + 1].view(1, len(mask), 1, 1, 2)  # (the masks are contiguous)
        # the strides are constants (inputs are multiples of 32), so an exported graph keeps any input size
        cx = (gx + p[..., 0].sigmoid()) * stride
        cy = (gy + p[..., 2].sigmoid()) * stride
        wh = torch.exp(p[..., 4:7:2].clamp(max=20.0)) * anchor  # mu_w, mu_h (slices, not index tensors)
        sigmas = p[..., 1:8:2].sigmoid()
        rest = p[..., 8:].sigmoid()
        rows.append(torch.cat([cx[..., None], cy[..., None], wh, sigmas, rest], -1).flatten(1, 3))
    return torch.cat(rows, 1)


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise IoU of (N, 4) and (M, 4) corner boxes (continuous, no +1 pixel)."""
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(-1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(-1)
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp(min=1e-12)


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Greedy non-maximum suppression; indices of the kept boxes, best score first."""
    order = scores.argsort(descending=True)
    boxes = boxes[order]
    iou = box_iou(boxes, boxes)
    n = len(order)
    keep = torch.ones(n, dtype=torch.bool, device=boxes.device)
    suppress = (iou > iou_threshold).triu(diagonal=1)
    for i in range(n):
        if keep[i]:
            keep &= ~suppress[i]
    return order[keep]


def postprocess(decoded: torch.Tensor, conf: float = 0.005, iou: float = 0.45, max_det: int = 300,
                max_candidates: int = 3000) -> list[torch.Tensor]:
    """Decoded rows -> per image a (M, 10) tensor of detections (columns :data:`DETECTION_COLUMNS`).

    Args:
        decoded: (B, N, 9 + C) from :func:`decode`.
        conf: keep detections whose Gaussian score exceeds this (darknet's ``-thresh``, 0.005 for mAP).
        iou: NMS threshold per class.
        max_det: detections kept per image after NMS, best first.
        max_candidates: the best-scoring candidates kept per image before NMS (bounds the
            quadratic NMS on an untrained model that scores everything).
    """
    out = []
    for rows in decoded:
        certainty = 1.0 - rows[:, 4:8].mean(1, keepdim=True)
        scores = rows[:, 8:9] * rows[:, 9:] * certainty
        idx, cls = (scores > conf).nonzero(as_tuple=True)
        s = scores[idx, cls]
        if len(s) > max_candidates:
            top = s.topk(max_candidates).indices
            idx, cls, s = idx[top], cls[top], s[top]
        r = rows[idx]
        corners = torch.cat([r[:, :2] - r[:, 2:4] / 2, r[:, :2] + r[:, 2:4] / 2], 1)
        kept = [k[nms(corners[k], s[k], iou)] for c in cls.unique() for k in [(cls == c).nonzero()[:, 0]]]
        keep = torch.cat(kept) if kept else cls.new_zeros(0)
        keep = keep[s[keep].argsort(descending=True)][:max_det]
        out.append(torch.cat([corners[keep], s[keep, None], cls[keep, None].to(corners.dtype), r[keep, 4:8]], 1))
    return out
