"""Minimal stand-ins for the packages the released GarmentTracking / GarmentNets code imports but that cannot be
installed on a CPU machine from PyPI (MinkowskiEngine, PyG 1.7.2 / torch_cluster / torch_scatter) or that only
serve logging and pictures (pytorch_lightning, wandb, numba, matplotlib, skimage).

Written for this project (not copied from those packages); each stand-in implements exactly the behaviour the
released models use, with the semantics of the versions the released code pinned (MinkowskiEngine 0.5,
PyG 1.7.2, torch_cluster 1.5.9 on CUDA, torch_scatter 2.0). `install()` registers them in `sys.modules`.
"""

import math
import sys
import types

import torch
import torch.nn as nn
import torch.nn.functional as F

# Filled by `fps` on every call: the start row of each sample (torch_cluster draws it at random), so a test can
# replay the same sampling.
FPS_STARTS = []


def _module(name, **attrs):
    m = types.ModuleType(name)
    m.__dict__.update(attrs)
    sys.modules[name] = m
    return m


# ------------------------------------------------------------------------------------------------------------------
# scatter (torch_scatter 2.0: empty targets are 0 for every reduction)
# ------------------------------------------------------------------------------------------------------------------

def scatter(src, index, dim=-1, out=None, dim_size=None, reduce="sum"):
    dim = dim % src.dim()
    if dim_size is None:
        dim_size = int(index.max()) + 1 if index.numel() else 0
    shape = list(src.shape)
    shape[dim] = dim_size
    idx = index
    if idx.dim() == 1:
        view = [1] * src.dim()
        view[dim] = -1
        idx = idx.view(view).expand_as(src)
    zeros = torch.zeros(shape, dtype=src.dtype, device=src.device)
    if reduce in ("sum", "add"):
        return zeros.scatter_add(dim, idx, src)
    if reduce == "mean":
        total = zeros.scatter_add(dim, idx, src)
        count = torch.zeros(shape, dtype=src.dtype).scatter_add(dim, idx, torch.ones_like(src))
        return total / count.clamp(min=1)
    if reduce == "max":
        return zeros.scatter_reduce(dim, idx, src, reduce="amax", include_self=False)
    if reduce == "min":
        return zeros.scatter_reduce(dim, idx, src, reduce="amin", include_self=False)
    raise ValueError(reduce)


def scatter_add(src, index, dim=-1, out=None, dim_size=None):
    return scatter(src, index, dim, dim_size=dim_size, reduce="sum")


def scatter_max(src, index, dim=-1, out=None, dim_size=None):
    return scatter(src, index, dim, dim_size=dim_size, reduce="max"), None


# ------------------------------------------------------------------------------------------------------------------
# torch_cluster / PyG 1.7.2
# ------------------------------------------------------------------------------------------------------------------

def _ranges(batch, n):
    if batch is None:
        return [(0, n)]
    counts = torch.bincount(batch)
    ends = torch.cumsum(counts, 0).tolist()
    starts = [0] + ends[:-1]
    return list(zip(starts, ends))


def fps(src, batch=None, ratio=0.5, random_start=True):
    """Farthest point sampling per sample: ceil(n·ratio) rows, starting at a random row (torch_cluster's default)
    or row 0; squared distances, first maximum on ties."""
    out = []
    for s, e in _ranges(batch, src.shape[0]):
        y = src[s:e]
        n = e - s
        m = int(math.ceil(n * ratio))
        start = int(torch.randint(n, (1,))) if random_start else 0
        FPS_STARTS.append(start)
        idx = [start]
        dist = (y - y[start]).pow(2).sum(1)
        for _ in range(1, m):
            j = int(torch.argmax(dist))
            idx.append(j)
            dist = torch.minimum(dist, (y - y[j]).pow(2).sum(1))
        out.append(torch.tensor(idx, dtype=torch.long) + s)
    return torch.cat(out)


def radius(x, y, r, batch_x=None, batch_y=None, max_num_neighbors=32, num_workers=1):
    """For every row of y (in order), the rows of x of the same sample with squared distance < r² (strict), the
    first `max_num_neighbors` in index order (torch_cluster's CUDA kernel). Returns (y rows, x rows)."""
    if batch_x is None:
        batch_x = torch.zeros(x.shape[0], dtype=torch.long)
    if batch_y is None:
        batch_y = torch.zeros(y.shape[0], dtype=torch.long)
    rows, cols = [], []
    for i in range(y.shape[0]):
        d = (x - y[i]).pow(2).sum(1)
        ok = torch.nonzero((d < r * r) & (batch_x == batch_y[i])).flatten()[:max_num_neighbors]
        rows.append(torch.full((ok.numel(),), i, dtype=torch.long))
        cols.append(ok)
    return torch.cat(rows), torch.cat(cols)


def knn(x, y, k, batch_x=None, batch_y=None, cosine=False, num_workers=1):
    """For every row of y, the k nearest rows of x of the same sample (squared distance, nearest first, lower
    index first on ties). Returns (y rows, x rows)."""
    if batch_x is None:
        batch_x = torch.zeros(x.shape[0], dtype=torch.long)
    if batch_y is None:
        batch_y = torch.zeros(y.shape[0], dtype=torch.long)
    rows, cols = [], []
    for i in range(y.shape[0]):
        d = (x - y[i]).pow(2).sum(1)
        d = torch.where(batch_x == batch_y[i], d, torch.full_like(d, float("inf")))
        kk = min(k, int((batch_x == batch_y[i]).sum()))
        order = torch.sort(d, stable=True).indices[:kk]
        rows.append(torch.full((kk,), i, dtype=torch.long))
        cols.append(order)
    return torch.cat(rows), torch.cat(cols)


def knn_interpolate(x, pos_x, pos_y, batch_x=None, batch_y=None, k=3, num_workers=1):
    """PyG 1.7.2: inverse squared distance weights (clamped at 1e-16) over the k nearest."""
    with torch.no_grad():
        y_idx, x_idx = knn(pos_x, pos_y, k, batch_x=batch_x, batch_y=batch_y)
        diff = pos_x[x_idx] - pos_y[y_idx]
        squared_distance = (diff * diff).sum(dim=-1, keepdim=True)
        weights = 1.0 / torch.clamp(squared_distance, min=1e-16)
    y = scatter_add(x[x_idx] * weights, y_idx, dim=0, dim_size=pos_y.size(0))
    y = y / scatter_add(weights, y_idx, dim=0, dim_size=pos_y.size(0))
    return y


def global_max_pool(x, batch, size=None):
    size = int(batch.max()) + 1 if size is None else size
    return scatter(x, batch, dim=0, dim_size=size, reduce="max")


class PointConv(nn.Module):
    """PyG 1.7.2 `PointConv(local_nn)`, max aggregation, message `local_nn([x_j, pos_j − pos_i])`, with its
    `add_self_loops=True`: edges whose source index equals their target index are removed, then the edge
    (i → i) is added for i < min(#sources, #targets) — source row i of the *whole* cloud to centre i."""

    def __init__(self, local_nn=None, global_nn=None, add_self_loops=True, **kwargs):
        super().__init__()
        self.local_nn = local_nn
        self.global_nn = global_nn
        self.add_self_loops = add_self_loops

    def forward(self, x, pos, edge_index):
        if not isinstance(x, tuple):
            x = (x, x)
        if not isinstance(pos, tuple):
            pos = (pos, pos)
        src, dst = edge_index[0], edge_index[1]
        if self.add_self_loops:
            keep = src != dst
            src, dst = src[keep], dst[keep]
            loops = torch.arange(min(pos[0].size(0), pos[1].size(0)), dtype=torch.long)
            src, dst = torch.cat([src, loops]), torch.cat([dst, loops])
        msg = pos[0][src] - pos[1][dst]
        if x[0] is not None:
            msg = torch.cat([x[0][src], msg], dim=1)
        if self.local_nn is not None:
            msg = self.local_nn(msg)
        out = scatter(msg, dst, dim=0, dim_size=pos[1].size(0), reduce="max")
        if self.global_nn is not None:
            out = self.global_nn(out)
        return out


class Batch:
    """torch_geometric.data.Batch as the released code uses it: keyword attributes and `num_graphs`."""

    def __init__(self, **kwargs):
        self.__dict__.update(kwargs)

    @property
    def num_graphs(self):
        return int(self.batch.max()) + 1


# ------------------------------------------------------------------------------------------------------------------
# MinkowskiEngine 0.5
# ------------------------------------------------------------------------------------------------------------------

class CoordinateManager:
    """Coordinate maps by tensor stride: absolute integer coordinates (batch, x, y, z), multiples of the stride.
    A strided map is the unique `floor(c / s)·s` of its parent, in order of first appearance."""

    def __init__(self, coords):
        self.maps = {1: coords}

    def stride_map(self, stride, parent):
        if stride not in self.maps:
            c = self.maps[parent].clone()
            c[:, 1:] = torch.div(c[:, 1:], stride, rounding_mode="floor") * stride
            seen, rows = set(), []
            for i, t in enumerate(map(tuple, c.tolist())):
                if t not in seen:
                    seen.add(t)
                    rows.append(i)
            self.maps[stride] = c[rows]
        return self.maps[stride]


def _keys(c):
    # (N, 4) int coordinates -> one int64 key each (batch < 2^12, |coord| < 2^16)
    c = c.to(torch.int64)
    off = 1 << 16
    return (((c[:, 0] * (1 << 17) + c[:, 1] + off) * (1 << 17) + c[:, 2] + off) * (1 << 17)) + c[:, 3] + off


def _lookup(table, queries):
    """Row of each query coordinate in `table`, −1 where absent."""
    tk = _keys(table)
    order = torch.argsort(tk)
    sk = tk[order]
    qk = _keys(queries)
    pos = torch.searchsorted(sk, qk).clamp(max=len(sk) - 1)
    hit = sk[pos] == qk
    return torch.where(hit, order[pos], torch.full_like(pos, -1))


def kernel_offsets_me(k):
    """ME's kernel offsets for an odd k: index kk = ix + k·iy + k²·iz (x fastest), offset (i − k//2)."""
    r = k // 2
    return [(ix - r, iy - r, iz - r) for iz in range(k) for iy in range(k) for ix in range(k)]


class SparseTensor:
    def __init__(self, features, coordinates=None, coordinate_map_key=None, coordinate_manager=None,
                 tensor_stride=1):
        self.F = features
        if coordinates is not None:
            c = coordinates.to(torch.int64)
            assert len(set(map(tuple, c.tolist()))) == c.shape[0], "stand-in: coordinates must be unique"
            self._manager = CoordinateManager(c)
            self.coordinate_map_key = 1
        else:
            self._manager = coordinate_manager
            self.coordinate_map_key = coordinate_map_key

    @property
    def coordinate_manager(self):
        return self._manager

    @property
    def C(self):
        return self._manager.maps[self.coordinate_map_key]

    @property
    def tensor_stride(self):
        return self.coordinate_map_key

    def _like(self, f):
        return SparseTensor(f, coordinate_map_key=self.coordinate_map_key, coordinate_manager=self._manager)

    def __add__(self, other):
        assert other.coordinate_map_key == self.coordinate_map_key
        return self._like(self.F + other.F)

    __iadd__ = __add__


class MinkowskiNetwork(nn.Module):
    def __init__(self, D):
        super().__init__()
        self.D = D


class MinkowskiConvolution(nn.Module):
    """Sparse conv: out[o] = Σ_kk Σ_{i: C_in[i] = o + d_kk·s_in} F[i]·W[kk] (+ bias (1, C)); a stride-2 conv
    writes the stride map of its input. Kernel (k³, Cin, Cout), or (Cin, Cout) for k = 1 (ME's layouts)."""

    transpose = False

    def __init__(self, in_channels, out_channels, kernel_size=-1, stride=1, dilation=1, bias=False,
                 kernel_generator=None, dimension=None, **kwargs):
        super().__init__()
        assert dilation == 1 and kernel_size % 2 == 1
        self.kernel_size, self.stride = kernel_size, stride
        shape = (in_channels, out_channels) if kernel_size == 1 else (kernel_size ** 3, in_channels, out_channels)
        self.kernel = nn.Parameter(torch.empty(*shape))
        self.bias = nn.Parameter(torch.empty(1, out_channels)) if bias else None
        n = (out_channels if self.transpose else in_channels) * kernel_size ** 3
        stdv = 1.0 / math.sqrt(n)
        nn.init.uniform_(self.kernel, -stdv, stdv)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -stdv, stdv)

    def _out_stride(self, s_in):
        return s_in * self.stride

    def forward(self, x):
        mgr, s_in = x._manager, x.coordinate_map_key
        s_out = self._out_stride(s_in)
        cin = x.C
        cout = mgr.maps[s_out] if self.transpose else (cin if s_out == s_in else mgr.stride_map(s_out, s_in))
        if self.kernel_size == 1 and s_out == s_in:
            out = x.F.mm(self.kernel)
        else:
            w = self.kernel if self.kernel.dim() == 3 else self.kernel.unsqueeze(0)
            out = torch.zeros(cout.shape[0], w.shape[2], dtype=x.F.dtype)
            # the region is laid at the finer of the two strides
            s_fine = s_out if self.transpose else s_in
            for kk, d in enumerate(kernel_offsets_me(self.kernel_size)):
                shift = torch.tensor([0, d[0], d[1], d[2]], dtype=torch.int64) * s_fine
                # forward: output o reads input at o + d; transpose: output f reads input at f − d
                q = cout - shift if self.transpose else cout + shift
                rows = _lookup(cin, q)
                hit = rows >= 0
                if hit.any():
                    out[hit] += x.F[rows[hit]].mm(w[kk])
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(out, coordinate_map_key=s_out, coordinate_manager=mgr)


class MinkowskiConvolutionTranspose(MinkowskiConvolution):
    transpose = True

    def _out_stride(self, s_in):
        return s_in // self.stride


class MinkowskiBatchNorm(nn.Module):
    def __init__(self, num_features, eps=1e-5, momentum=0.1, affine=True, track_running_stats=True):
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum, affine=affine,
                                 track_running_stats=track_running_stats)

    def forward(self, x):
        return x._like(self.bn(x.F))


def me_cat(*xs):
    assert all(x.coordinate_map_key == xs[0].coordinate_map_key for x in xs)
    return xs[0]._like(torch.cat([x.F for x in xs], dim=1))


def me_relu(x):
    return x._like(F.relu(x.F))


def sparse_quantize(coordinates, features=None, labels=None, return_index=False, return_inverse=False,
                    quantization_size=None, **kwargs):
    """Unique floor(coordinates / quantization_size), first occurrence kept, in order of appearance."""
    c = torch.as_tensor(coordinates)
    if quantization_size is not None:
        c = c / quantization_size
    c = torch.floor(c).to(torch.int64)
    seen, rows = {}, []
    for i, t in enumerate(map(tuple, c.tolist())):
        if t not in seen:
            seen[t] = i
            rows.append(i)
    rows = torch.tensor(rows, dtype=torch.long)
    return (c[rows], rows) if return_index else c[rows]


# ------------------------------------------------------------------------------------------------------------------
# pytorch_lightning, wandb and the picture libraries: import shims
# ------------------------------------------------------------------------------------------------------------------

class LightningModule(nn.Module):
    def save_hyperparameters(self, *args, **kwargs):
        pass

    def log(self, *args, **kwargs):
        pass

    @property
    def device(self):
        return torch.device("cpu")


def install():
    """Registers every stand-in in `sys.modules` (call before importing the released code)."""
    _module("torch_scatter", scatter=scatter, scatter_add=scatter_add, scatter_max=scatter_max)
    _module("torch_cluster", fps=fps, radius=radius, knn=knn)
    tg = _module("torch_geometric")
    tg.data = _module("torch_geometric.data", Batch=Batch, Data=Batch, DataLoader=object)
    tg.nn = _module("torch_geometric.nn", PointConv=PointConv, fps=fps, radius=radius,
                    global_max_pool=global_max_pool, knn_interpolate=knn_interpolate, knn=knn)
    tg.datasets = _module("torch_geometric.datasets", ModelNet=object)
    tg.transforms = _module("torch_geometric.transforms")
    me = _module("MinkowskiEngine", SparseTensor=SparseTensor, MinkowskiNetwork=MinkowskiNetwork,
                 MinkowskiConvolution=MinkowskiConvolution,
                 MinkowskiConvolutionTranspose=MinkowskiConvolutionTranspose,
                 MinkowskiBatchNorm=MinkowskiBatchNorm, cat=me_cat)
    me.MinkowskiFunctional = _module("MinkowskiEngine.MinkowskiFunctional", relu=me_relu)
    me.utils = _module("MinkowskiEngine.utils", sparse_quantize=sparse_quantize)
    pl = _module("pytorch_lightning", LightningModule=LightningModule, __version__="1.4.9")
    pl.LightningDataModule = object
    _module("wandb", Image=lambda *a, **k: None, init=lambda *a, **k: None)
    _module("numba", jit=lambda *a, **k: (a[0] if a and callable(a[0]) else (lambda f: f)))
    _module("matplotlib")
    _module("matplotlib.cm", get_cmap=lambda *a, **k: None)
    _module("skimage")
    _module("skimage.transform", resize=lambda *a, **k: None)
    # The released code asks tensors for `get_device()` (−1 on the CPU) and moves new tensors there; on the CPU
    # torch refuses device −1, so the stand-in answers "cpu".
    torch.Tensor.get_device = lambda self: torch.device("cpu")
