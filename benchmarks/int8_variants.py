"""What int8 quantization costs, variant by variant: mAP-50 of trained models and the full model's speed.

    python benchmarks/int8_variants.py [--dataset runs/demo-seed4/dataset \
        --models runs/demo-seed4/runs/fused/best.pt,runs/demo-seed4/runs/xyz/best.pt] [--speed] [--out /tmp/int8]

For every variant (the operator types quantized in the network's body and the calibration method; the
first is ``fusion export --int8``'s default) each model is exported as int8, calibrated on 64 training
samples of the dataset, and scored on its test split (darknet AP-50, no bootstrap); the float32 checkpoint
is scored alongside. With ``--speed``, the untrained full model at 512x512 is exported once per variant and
ONNX Runtime float32 and int8 are timed on one input, 5 runs each after a warm-up, alternating files, two
rounds; the ratio float32 / int8 is printed per round.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from fusion_eval.evaluate import EvalSettings, evaluate
from fusion_train.checkpoint import save_checkpoint
from fusion_train.config import ModelConfig
from fusion_train.data import Normalization
from fusion_train.export import Int8Request, export
from fusion_train.model import build_model
from fusion_train.quantize import QUANTIZED_OPS

from fusion_data.config import load_model, resolve_preset

EVERY_OP = ("Conv", "LeakyRelu", "Add", "Concat", "Resize", "MaxPool")
#: name -> (operator types, calibration method); the first is the default of fusion export --int8.
VARIANTS = {
    "conv, percentile (default)": (QUANTIZED_OPS, "percentile"),
    "conv, minmax": (QUANTIZED_OPS, "minmax"),
    "conv + leakyrelu, percentile": (("Conv", "LeakyRelu"), "percentile"),
    "every op, percentile": (EVERY_OP, "percentile"),
    "every op, minmax": (EVERY_OP, "minmax"),
}
ROWS = ("GL", "LL", "CD", "SUM", "GL-D+SUM")


def scores(model: Path, dataset: Path, out: Path) -> str:
    r = evaluate(model, dataset, EvalSettings(bootstrap=0, examples=0), out)
    return " / ".join(f"{100 * r.rows[k].map_darknet:.2f}" for k in ROWS)


def accuracy(models: list[Path], dataset: Path, out: Path) -> None:
    print(f"mAP-50 on the test split ({' / '.join(ROWS)})")
    for model in models:
        tag = model.parent.name
        print(f"{tag} float32: {scores(model, dataset, out / f'{tag}-fp32')}", flush=True)
        for i, (name, (ops, method)) in enumerate(VARIANTS.items()):
            path = out / f"{tag}.v{i}.int8.onnx"
            export(model, "onnx", path, int8=Int8Request(dataset, method=method, ops=ops))
            print(f"{tag} int8 {name}: {scores(path, dataset, out / f'{tag}-v{i}')}", flush=True)


def _median_ms(session: object, x: np.ndarray) -> float:
    session.run(None, {"images": x})  # type: ignore[attr-defined]
    times = []
    for _ in range(5):
        t = time.perf_counter()
        session.run(None, {"images": x})  # type: ignore[attr-defined]
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def speed(out: Path) -> None:
    import onnxruntime as ort

    cfg = load_model(ModelConfig, resolve_preset("model", "full"))
    torch.manual_seed(0)
    ckpt = out / "full.pt"
    save_checkpoint(ckpt, {"model": cfg.model_dump(mode="json"), "modality": "fused", "classes": ["target"],
                           "normalization": Normalization().to_dict(), "anchors": [list(a) for a in cfg.anchors],
                           "imgsz": [512, 512], "state_dict": build_model(cfg, "fused", 1).eval().state_dict()})
    x = np.random.default_rng(0).random((1, 6, 512, 512), np.float32)
    files = {"float32": export(ckpt, "onnx", out / "full.onnx").path}
    for i, (name, (ops, _)) in enumerate(VARIANTS.items()):
        if ops not in [VARIANTS[n][0] for n in list(VARIANTS)[:i]]:  # the method does not change the time
            files[name] = export(ckpt, "onnx", out / f"full.v{i}.int8.onnx",
                                 int8=Int8Request(None, method="minmax", inputs=(x,), ops=ops)).path
    sessions = {n: ort.InferenceSession(str(f), providers=["CPUExecutionProvider"]) for n, f in files.items()}
    for round_ in (1, 2):
        ms = {n: _median_ms(s, x) for n, s in sessions.items()}
        print(f"round {round_}: " + ", ".join(f"{n} {v:.1f} ms" + ("" if n == "float32" else
                                             f" ({ms['float32'] / v:.2f}x)") for n, v in ms.items()), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path)
    parser.add_argument("--models", default="", help="checkpoints, comma separated (none: --speed only)")
    parser.add_argument("--speed", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("/tmp/int8-variants"))
    args = parser.parse_args()
    if args.models and args.dataset is None:
        parser.error("--models needs --dataset")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.models:
        accuracy([Path(m) for m in args.models.split(",")], args.dataset, args.out)
    if args.speed:
        speed(args.out)


if __name__ == "__main__":
    main()
