"""The Gaussian YOLOv3 loss, as the reference code (jwchoi384/Gaussian_YOLOv3, ``gaussian_yolo_layer.c``).

Targets: one row per ground-truth box, ``(image index, class, cx, cy, w, h)``
in input pixels. Per box, the best of the nine anchors by shape IoU (both
boxes centred) is responsible if it belongs to the head's mask, at the cell
holding the box centre. With ``iou_thresh`` below 1 (AlexeyAB's option;
YOLOv4 uses 0.213), every other anchor whose shape IoU with the box exceeds
it is responsible too, in its own head at the cell of the centre: a box
between two similar anchors then trains both instead of one chosen by a
pixel of size. Terms, summed and divided by the batch size (darknet
sums deltas over the batch and divides the learning rate by it):

- box: for each coordinate of a responsible anchor, the Gaussian negative
  log-likelihood ``-(scale / 2) log(N + 1e-9)`` with
  ``N = exp(-z^2 / 2) / (sqrt(2 pi) (sigma + 0.3))``, ``z = (t - mu) / sigma``
  and ``scale = 2 - w h`` (w, h of the box relative to the input). Targets as
  darknet: ``t_x`` the centre's offset in its cell, ``t_w = log(w / anchor_w)``.
- objectness: binary cross-entropy, target 1 at responsible anchors, 0
  elsewhere except where the predicted box overlaps some ground truth of its
  image with IoU > ``ignore_thresh`` (0.5): those negatives are ignored.
- classes: binary cross-entropy per class at responsible anchors.

Gradient. The reference writes its backward pass by hand: it computes the
derivative with respect to each activated output (sigmoid of mu_x, mu_y, of
the sigmas, of objectness and classes) and applies it to the raw output as it
is, skipping the sigmoid's derivative. For objectness and classes that is
exactly the gradient of BCE with logits (p - t), which autograd also gives.
For the box means mu_x, mu_y and the four sigmas it is not: autograd
multiplies by ``s (1 - s)``, at most 1/4. We use the true gradient by default
(``gradient: autograd``: the loss we report is the function we descend, and
mixed precision and Adam behave as documented); ``gradient: darknet`` passes
the gradient through those sigmoids unchanged to reproduce the reference's
updates.

Options from the AlexeyAB port: ``iou_normalizer`` and ``uc_normalizer``
scale the gradient of the box means and of the sigmas (the reported loss is
unchanged), ``obj_normalizer`` the objectness term, and
``box: nll+giou`` trains the box means with 1 - GIoU instead of the NLL,
the sigmas still with the NLL.

Numerics: the log-likelihood is computed in log space,
``log(N + 1e-9) = logaddexp(log N, log 1e-9)``, and sigma is clamped at 1e-9,
so a vanishing sigma gives the reference's constant ``-log(1e-9)`` loss and a
zero gradient instead of a NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from fusion_train.config import LossConfig
from fusion_train.decode import box_iou, split_head
from fusion_train.detectors.base import LossParts
from fusion_train.model import MASKS

SIGMA_CONST = 0.3
EPS = 1e-9
_LOG_EPS = math.log(EPS)
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


class _SigmoidPassThrough(torch.autograd.Function):
    """Sigmoid forward, identity backward: the reference's update of a sigmoid output."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        return x.sigmoid()

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return grad


class _ScaleGrad(torch.autograd.Function):
    """Identity forward, gradient times ``k`` backward (the port's normalisers)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, k: float) -> torch.Tensor:
        ctx.k = k
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        return grad * ctx.k, None


def gaussian_nll(t: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``-(scale / 2) log(N(t; mu, sigma) + 1e-9)`` with the reference's density, elementwise."""
    sigma = sigma.clamp(min=EPS)
    z = (t - mu) / sigma
    log_n = -0.5 * z * z - _LOG_SQRT_2PI - torch.log(sigma + SIGMA_CONST)
    return -(scale / 2) * torch.logaddexp(log_n, torch.full_like(log_n, _LOG_EPS))


def wh_iou(wh_a: torch.Tensor, wh_b: torch.Tensor) -> torch.Tensor:
    """IoU of boxes sharing a centre, (N, 2) x (M, 2) -> (N, M): darknet's anchor matching."""
    inter = torch.minimum(wh_a[:, None], wh_b[None]).prod(-1)
    return inter / (wh_a.prod(-1)[:, None] + wh_b.prod(-1)[None] - inter)


def _corners(cxcywh: torch.Tensor) -> torch.Tensor:
    return torch.cat([cxcywh[..., :2] - cxcywh[..., 2:] / 2, cxcywh[..., :2] + cxcywh[..., 2:] / 2], -1)


def giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Generalised IoU of matched (N, 4) centre-size boxes."""
    a, b = _corners(a), _corners(b)
    inter = (torch.minimum(a[:, 2:], b[:, 2:]) - torch.maximum(a[:, :2], b[:, :2])).clamp(min=0).prod(-1)
    area_a, area_b = (a[:, 2:] - a[:, :2]).prod(-1), (b[:, 2:] - b[:, :2]).prod(-1)
    union = area_a + area_b - inter
    hull = (torch.maximum(a[:, 2:], b[:, 2:]) - torch.minimum(a[:, :2], b[:, :2])).prod(-1)
    return inter / union.clamp(min=1e-12) - (hull - union) / hull.clamp(min=1e-12)


class GaussianYoloLoss:
    """Callable: ``loss(outputs, targets, input_hw)`` -> :class:`LossParts`.

    Args:
        anchors: (9, 2) anchor sizes in input pixels.
        num_classes: C.
        config: the options (defaults reproduce the reference).
    """

    def __init__(self, anchors: torch.Tensor, num_classes: int, config: LossConfig | None = None) -> None:
        self.anchors = torch.as_tensor(anchors, dtype=torch.float32)
        self.num_classes = num_classes
        self.config = config or LossConfig()

    def _sigmoid(self, x: torch.Tensor) -> torch.Tensor:
        return _SigmoidPassThrough.apply(x) if self.config.gradient == "darknet" else x.sigmoid()

    def __call__(self, outputs: tuple[torch.Tensor, ...], targets: torch.Tensor,
                 input_hw: tuple[int, int]) -> LossParts:
        device = outputs[0].device
        batch = outputs[0].shape[0]
        anchors = self.anchors.to(device)
        targets = targets.to(device, torch.float32)
        matches = self._matches(targets, anchors)
        box_loss = obj_loss = cls_loss = torch.zeros((), device=device)
        for raw, mask in zip(outputs, MASKS, strict=True):
            head = self._head(raw, anchors[list(mask)], input_hw)
            obj_target = torch.zeros_like(head.p[..., 8], memory_format=torch.contiguous_format)
            obj_weight = self._ignore_weights(head, targets, batch)
            found = self._responsible(head, targets, matches, mask)
            if found is not None:
                box, cls = self._positive_terms(head, found)
                box_loss, cls_loss = box_loss + box, cls_loss + cls
                obj_target[found.sel] = 1.0
                obj_weight[found.sel] = 1.0
            obj_loss = obj_loss + self.config.obj_normalizer * (F.binary_cross_entropy_with_logits(
                head.p[..., 8], obj_target, reduction="none") * obj_weight).sum()
        box_loss, obj_loss, cls_loss = box_loss / batch, obj_loss / batch, cls_loss / batch
        return LossParts(box_loss + obj_loss + cls_loss, box_loss, obj_loss, cls_loss)

    def _head(self, raw: torch.Tensor, anchor: torch.Tensor, input_hw: tuple[int, int]) -> _Head:
        p = split_head(raw.float(), self.num_classes)
        _, _, gh, gw, _ = p.shape
        in_h, in_w = input_hw
        return _Head(p, anchor, in_w / gw, in_h / gh, in_w, in_h, self._sigmoid(p[..., 0]), self._sigmoid(p[..., 2]),
                     self._sigmoid(p[..., [1, 3, 5, 7]]), p[..., 4], p[..., 6])

    def _ignore_weights(self, head: _Head, targets: torch.Tensor, batch: int) -> torch.Tensor:
        """Objectness weights: 0 where a predicted box (no gradient) overlaps a truth of its image beyond
        ``ignore_thresh``, else 1."""
        p, anchor = head.p, head.anchor
        _, na, gh, gw, _ = p.shape
        obj_weight = torch.ones_like(p[..., 8], memory_format=torch.contiguous_format)  # .view below
        with torch.no_grad():
            gy, gx = torch.meshgrid(torch.arange(gh, device=p.device), torch.arange(gw, device=p.device),
                                    indexing="ij")
            pred = torch.stack([(gx + head.mu_x) * head.sx, (gy + head.mu_y) * head.sy,
                                torch.exp(head.mu_w.clamp(max=20)) * anchor[:, 0].view(1, na, 1, 1),
                                torch.exp(head.mu_h.clamp(max=20)) * anchor[:, 1].view(1, na, 1, 1)], -1)
            for b in range(batch):
                truth = targets[targets[:, 0] == b]
                if len(truth):
                    best = box_iou(_corners(pred[b].reshape(-1, 4)), _corners(truth[:, 2:6])).amax(1)
                    obj_weight[b].view(-1)[best > self.config.ignore_thresh] = 0.0
        return obj_weight

    def _matches(self, targets: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """(T, 9) booleans: the anchors each truth trains, its best by shape IoU and, with ``iou_thresh`` below
        1, every other anchor whose shape IoU with it exceeds the threshold (AlexeyAB's rule)."""
        if not len(targets):
            return torch.zeros((0, len(anchors)), dtype=torch.bool, device=targets.device)
        iou = wh_iou(targets[:, 4:6], anchors)
        matches = F.one_hot(iou.argmax(1), len(anchors)).bool()
        if self.config.iou_thresh < 1.0:
            matches |= iou > self.config.iou_thresh
        return matches

    @staticmethod
    def _responsible(head: _Head, targets: torch.Tensor, matches: torch.Tensor,
                     mask: tuple[int, ...]) -> _Positives | None:
        """The (truth, anchor) pairs of ``matches`` whose anchor belongs to this head, at the cell of the truth's
        centre (None: no such pair)."""
        _, na, gh, gw, _ = head.p.shape
        truth_idx, a_idx = matches[:, list(mask)].nonzero(as_tuple=True)  # in the truths' order
        t = targets[truth_idx]
        if not len(t):
            return None
        b_idx = t[:, 0].long()
        gxf, gyf = t[:, 2] / head.sx, t[:, 3] / head.sy
        i = gxf.long().clamp(0, gw - 1)
        j = gyf.long().clamp(0, gh - 1)
        # a later box overwrites an earlier one at the same anchor and cell (its box, as darknet; darknet
        # also keeps the earlier box's class as a second positive class, we keep the later one only)
        key = ((b_idx * na + a_idx) * gh + j) * gw + i
        order = torch.arange(len(key), device=targets.device)
        last = torch.zeros(int(key.max()) + 1, dtype=torch.long, device=targets.device).scatter_reduce(
            0, key, order, reduce="amax", include_self=False)
        keep = last[key] == order
        t, a_idx, b_idx, i, j, gxf, gyf = (v[keep] for v in (t, a_idx, b_idx, i, j, gxf, gyf))
        return _Positives(t, a_idx, (b_idx, a_idx, j, i), i, j, gxf - i, gyf - j)

    def _positive_terms(self, head: _Head, pos: _Positives) -> tuple[torch.Tensor, torch.Tensor]:
        """The box and class terms of the responsible anchors."""
        cfg, t, anchor, sel = self.config, pos.t, head.anchor, pos.sel
        scale = 2.0 - (t[:, 4] / head.in_w) * (t[:, 5] / head.in_h)
        tw = torch.log(t[:, 4] / anchor[pos.a_idx, 0])
        th = torch.log(t[:, 5] / anchor[pos.a_idx, 1])
        mus = torch.stack([head.mu_x[sel], head.mu_y[sel], head.mu_w[sel], head.mu_h[sel]], 1)
        sigmas = head.sig[sel]
        targets_t = torch.stack([pos.tx, pos.ty, tw, th], 1)
        sig_g = _ScaleGrad.apply(sigmas, cfg.uc_normalizer)
        if cfg.box == "nll":
            mus_g = _ScaleGrad.apply(mus, cfg.iou_normalizer)
            box = gaussian_nll(targets_t, mus_g, sig_g, scale[:, None]).sum()
        else:
            box = gaussian_nll(targets_t, mus.detach(), sig_g, scale[:, None]).sum()
            pred_box = torch.stack([(pos.i + mus[:, 0]) * head.sx, (pos.j + mus[:, 1]) * head.sy,
                                    torch.exp(mus[:, 2].clamp(max=20)) * anchor[pos.a_idx, 0],
                                    torch.exp(mus[:, 3].clamp(max=20)) * anchor[pos.a_idx, 1]], 1)
            box = box + cfg.iou_normalizer * (1.0 - giou(pred_box, t[:, 2:6])).sum()
        cls_target = F.one_hot(t[:, 1].long(), self.num_classes).float()
        cls = F.binary_cross_entropy_with_logits(head.p[..., 9:][sel], cls_target, reduction="sum")
        return box, cls


@dataclass
class _Head:
    """One head's activated outputs: ``p`` (B, 3, H, W, 9 + C) raw, its anchors (3, 2), cell size in pixels."""

    p: torch.Tensor
    anchor: torch.Tensor
    sx: float
    sy: float
    in_w: int
    in_h: int
    mu_x: torch.Tensor
    mu_y: torch.Tensor
    sig: torch.Tensor
    mu_w: torch.Tensor
    mu_h: torch.Tensor


@dataclass
class _Positives:
    """The responsible anchors of a head: their truths, anchor index, index tuple ``sel`` into the head,
    cells (i, j) and offset targets (tx, ty)."""

    t: torch.Tensor
    a_idx: torch.Tensor
    sel: tuple[torch.Tensor, ...]
    i: torch.Tensor
    j: torch.Tensor
    tx: torch.Tensor
    ty: torch.Tensor
