"""Checks the MinkowskiEngine stand-in (shims.py) against ../shared/fixtures/sparse_conv (torch float64 goldens,
kernel index z-fastest: kk = (a·k + b)·k + c), after permuting the fixture's kernels into ME's x-fastest order.

    python scripts/released/check_shims.py [path/to/sparse_conv_golden.safetensors]
"""

import os
import sys

import torch
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(__file__))
import shims  # noqa: E402

shims.install()
import MinkowskiEngine as ME  # noqa: E402


def me_kernel(w, k):
    """(k³, Cin, Cout) z-fastest -> ME's x-fastest."""
    r = k // 2
    out = torch.empty_like(w)
    for kk, (dx, dy, dz) in enumerate(shims.kernel_offsets_me(k)):
        out[kk] = w[((dx + r) * k + (dy + r)) * k + (dz + r)]
    return out


def batched(c):
    return torch.cat([torch.zeros(c.shape[0], 1, dtype=torch.int64), c.to(torch.int64)], 1)


def main():
    root = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "fixtures", "sparse_conv")
    path = sys.argv[1] if len(sys.argv) > 1 else os.path.join(root, "sparse_conv_golden.safetensors")
    t = load_file(path)
    worst = 0.0
    for name, k, stride, transpose in [("subm3", 3, 1, False), ("subm5", 5, 1, False), ("down3", 3, 2, False),
                                       ("up3", 3, 2, True)]:
        feats = t[f"{name}.features"]
        w = me_kernel(t[f"{name}.weight"], k)
        cls = ME.MinkowskiConvolutionTranspose if transpose else ME.MinkowskiConvolution
        conv = cls(w.shape[1], w.shape[2], kernel_size=k, stride=stride, dimension=3)
        conv.kernel.data.copy_(w)
        if transpose:
            # fine sites at stride 1, coarse sites (given in coarse units) at stride 2
            fine = batched(t[f"{name}.out_coords"])
            x = ME.SparseTensor(torch.zeros(fine.shape[0], 1), coordinates=fine)
            coarse = batched(t[f"{name}.coords"])
            coarse[:, 1:] *= 2
            x._manager.maps[2] = coarse
            x = ME.SparseTensor(feats, coordinate_map_key=2, coordinate_manager=x._manager)
            out = conv(x).F
            want = t[f"{name}.output"]
        else:
            x = ME.SparseTensor(feats, coordinates=batched(t[f"{name}.coords"]))
            y = conv(x)
            out = y.F
            want = t[f"{name}.output"]
            if stride == 2:
                oc = batched(t[f"{name}.out_coords"])
                oc[:, 1:] *= 2
                rows = shims._lookup(y.C, oc)
                assert (rows >= 0).all() and y.C.shape[0] == oc.shape[0]
                out = out[rows]
        err = float((out.double() - want.double()).abs().max() / want.double().abs().max())
        worst = max(worst, err)
        print(f"{name}: max |error| / max |value| = {err:.2e}")
    assert worst <= 1e-5, worst
    print("MinkowskiEngine stand-in matches the sparse-conv fixture")


if __name__ == "__main__":
    main()
