"""How this CPU rounds mhrl's bf16 products, to compare one bf16 engine with another without the
other machine at hand.

    python results/studies/precision_ab/bf16_rounding.py     # about a second; output: bf16_rounding.txt

Under --precision bf16 a hidden layer (mhrl.BF16Linear) rounds its input, weight and bias to bf16;
its forward product and the two products of its backward pass (input and weight gradients) come out
in bf16, as does the bias gradient (a sum over the batch). Both of Intel's bf16 instructions,
AVX512-BF16's VDPBF16PS and AMX's TDPBF16PS, multiply bf16 pairs and add them into fp32
accumulators, each accumulation rounded to nearest even, denormals flushed, MXCSR ignored (Intel's
definitions of the two instructions). So a product from either engine is
the exact product of the bf16 operands, rounded once to bf16, except where the order of the fp32
additions moves a value across a rounding boundary: then it is one bf16 step (ulp) away. This
script measures that on the CPU it runs on, for the shapes of the authors' settings (batch 1024,
width 256, FetchPush's 31 inputs to the first layer), against an exact float64 reference rounded to
bf16 once. It prints, per product, the share of values equal to that reference, the largest
distance from it (large only where the terms cancel, so that the result is small beside them), and
the share that lies within the rounding of the exact value widened by the worst-case error of fp32
accumulation (terms x 2^-24 x the sum of the terms' magnitudes). Where all lie within and nearly
all are equal, the engine rounds as the instructions are defined to, and two CPUs that both print
that differ only where the order of fp32 additions tips a value over a rounding boundary.

A product accumulated in bf16 instead (each partial sum rounded) is also measured: that is what a
different rounding would look like, far from the reference, so the check can tell the two apart.
"""
from __future__ import annotations

import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))))
import mhrl  # noqa: E402

SHAPES = [(1024, 31, 256), (1024, 256, 256)]  # (batch, inputs, outputs): a first and a later hidden layer


def round_to_bf16(x: np.ndarray) -> np.ndarray:
    """Exact round-to-nearest-even of float64 values to bf16's 8 significant bits (as float64)."""
    mantissa, exponent = np.frexp(x)  # x = mantissa * 2**exponent, 0.5 <= |mantissa| < 1
    return np.ldexp(np.rint(mantissa * 256.0), exponent - 8)  # np.rint rounds halves to even


def ulps_from(value: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """|value - reference| in steps of bf16 at the reference's magnitude."""
    _, exponent = np.frexp(reference)
    return np.abs(value - reference) / np.ldexp(1.0, exponent - 8)


def products(batch: int, n_in: int, n_out: int, generator: torch.Generator) -> dict:
    """The four bf16 results of one BF16Linear, forward and backward, each with the exact float64
    value from the same bf16 operands, the sum of its terms' magnitudes, and its number of terms."""
    layer = mhrl.BF16Linear(n_in, n_out)
    x = torch.randn(batch, n_in, generator=generator).requires_grad_()
    grad_y = torch.randn(batch, n_out, generator=generator).to(torch.bfloat16)
    y = layer(x)
    y.backward(grad_y)
    xs, w, b = (t.detach().to(torch.bfloat16).double().numpy() for t in (x, layer.weight, layer.bias))
    dy = grad_y.double().numpy()
    result = {"forward y = x W^T + b": (y, xs @ w.T + b, abs(xs) @ abs(w.T) + abs(b), n_in + 1),
              "input gradient dy W": (x.grad, dy @ w, abs(dy) @ abs(w), n_out),
              "weight gradient dy^T x": (layer.weight.grad, dy.T @ xs, abs(dy.T) @ abs(xs), batch),
              "bias gradient sum of dy": (layer.bias.grad, dy.sum(0), abs(dy).sum(0), batch)}
    return {name: (value.detach().double().numpy(), *rest) for name, (value, *rest) in result.items()}


def bf16_accumulated(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b with every partial sum rounded to bf16: a rounding unlike either engine's."""
    total = np.zeros((a.shape[0], b.shape[1]))
    for k in range(a.shape[1]):
        total = round_to_bf16(total + a[:, k:k + 1] * b[k:k + 1, :])
    return total


def compare(value: np.ndarray, exact: np.ndarray, magnitude: np.ndarray, terms: int) -> tuple[float, float, float]:
    """(fraction equal to the exact value rounded once, largest distance from it in ulps, fraction
    within the rounding of exact +- the worst fp32 accumulation error, terms * 2**-24 * magnitude)."""
    slack = terms * 2.0 ** -24 * magnitude
    within = (round_to_bf16(exact - slack) <= value) & (value <= round_to_bf16(exact + slack))
    distance = ulps_from(value, round_to_bf16(exact))
    return float(np.mean(distance == 0)), float(distance.max()), float(np.mean(within))


def measure(seed: int = 0) -> list[tuple[str, float, float, float]]:
    """(what, *compare) for each product and shape, then for the bf16-accumulated contrast."""
    generator, rows = torch.Generator().manual_seed(seed), []
    for batch, n_in, n_out in SHAPES:
        for name, found in products(batch, n_in, n_out, generator).items():
            rows.append((f"{name}, {batch} x {n_in} -> {n_out}", *compare(*found)))
    x = round_to_bf16(torch.randn(256, 256, generator=generator).double().numpy())
    w = round_to_bf16(torch.randn(256, 256, generator=generator).double().numpy())
    rows.append(("for contrast, a product accumulated in bf16, 256 x 256 -> 256",
                 *compare(bf16_accumulated(x, w), x @ w, abs(x) @ abs(w), 256)))
    return rows


def main() -> None:
    torch.set_num_threads(1)
    flags = mhrl.cpu_flags()
    engine = "AMX" if "amx_bf16" in flags else "AVX512-BF16" if "avx512_bf16" in flags else "emulated"
    print(f"bf16 products on this CPU: {engine}; torch {torch.__version__}; one thread")
    print(f"{'product':64s} {'= exact, rounded once':>21s} {'largest distance':>16s} {'within fp32 accumulation':>25s}")
    for what, equal, largest, within in measure():
        print(f"{what:64s} {100 * equal:20.3f}% {largest:12.0f} ulp {100 * within:24.3f}%")


if __name__ == "__main__":
    main()
