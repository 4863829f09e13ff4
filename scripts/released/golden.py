"""Golden outputs of the released GarmentTracking and GarmentNets code, for tests/released_parity.rs.

Imports the released modules from checkouts of the released repositories (never copied here), with the
stand-ins of shims.py for what cannot be installed on a CPU machine, builds both models from their released YAML
configs at reduced widths (REDUCED below), draws random weights and BatchNorm/GroupNorm statistics, runs seeded
inputs taken from ../shared/fixtures/vrfolding/ in eval mode, and writes

- tests/fixtures/released/golden.safetensors: inputs (`<model>.in.*`) and per-stage outputs (`<model>.out.*`),
  with the reduced configs as JSON in the metadata;
- tests/fixtures/released/manifest.json: names and shapes of the full-size (released YAML) state dicts;
- tests/fixtures/released/{garmenttracking,garmentnets}-tiny.ckpt: the reduced models (their weights: random,
  with random norm statistics) saved the way PyTorch Lightning 1.4 saves a checkpoint (state_dict, optimizer
  state, hyper-parameters as the hydra training scripts leave them).

    python scripts/released/golden.py --garmenttracking PATH --garmentnets PATH [--out tests/fixtures/released]

(or GARMENTTRACKING_REPO / GARMENTNETS_REPO). CPU, one thread, fixed seeds: reruns are bit for bit identical.
"""

import argparse
import json
import os
import subprocess
import sys

import numpy as np
import torch
import yaml
import zarr
from omegaconf import OmegaConf
from safetensors.torch import save_file

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import shims  # noqa: E402

# The released commits this script was written against (docs/compatibility.md).
GARMENTTRACKING_COMMIT = "83d3a085e5e6b30f81ab05ea75e37798d3221d5d"
GARMENTNETS_COMMIT = "e6ba53dfae080114158e3225c46e66d609f55d1d"

# Sizes of the golden run.
B, N_GT, M_GT, N_GN, Q_GN = 2, 200, 300, 300, 300
VOXEL = 0.0025

# Reduced widths: every width of the released YAMLs scaled down so that the fixture stays small; the computation
# is the released one.
REDUCED_GT = {
    "sparse_unet3d_encoder_params": {"out_channels": 16, "CHANNELS": [None, 8, 8, 16, 16],
                                     "TR_CHANNELS": [None, 8, 8, 8, 16]},
    "transformer_params": {"input_size": N_GT, "d_model": 16, "key_feature_dim": 16,
                           "fea_channels": [16, 32, 32], "nocs_channels": [32, 32, 32, 192]},
    "nocs_refiner_params": {"pc_pointnet_channels": [3 + 3 + 192 + 32, 32, 32, 64],
                            "mesh_pointnet_channels": [3, 16, 32, 64],
                            "pc_refine_mlp_channels": [64 + 32 + 64, 64, 32, 192],
                            "mesh_refine_pointnet_channels": [64 + 16 + 64, 32, 32, 64],
                            "mesh_refine_mlp_channels": [64, 32, 16, 6]},
    "volume_agg_params": {"nn_channels": [32 + 6, 32, 8], "grid_shape": [16, 16, 16]},
    "unet3d_params": {"in_channels": 8, "out_channels": 8, "f_maps": 4, "num_groups": 4},
    "surface_decoder_params": {"nn_channels": [8, 32, 32, 3]},
}
# PointNet2NOCS hard-codes its widths: each MLP the released constructor asks for is built at the reduced width
# of this table, and its five Linear layers are replaced by ones of the reduced widths (same kinds, same forward).
REDUCED_GN_MLP = {
    (6, 64, 64, 128): [6, 8, 8, 16],
    (131, 128, 128, 256): [19, 16, 16, 32],
    (259, 256, 512, 1024): [35, 32, 32, 64],
    (1280, 256, 256): [96, 32, 32],
    (384, 256, 128): [48, 32, 16],
    (131, 128, 128, 128): [19, 16, 16, 16],
}
GN_FEATURE, GN_GLOBAL = 16, 64
REDUCED_GN = {
    "volume_agg_params": {"nn_channels": [GN_FEATURE + 9, GN_FEATURE + 9, 8], "grid_shape": [16, 16, 16]},
    "unet3d_params": {"in_channels": 8, "out_channels": 8, "f_maps": 4, "num_groups": 4},
    "volume_decoder_params": {"nn_channels": [8, 32, 32, 1]},
    "surface_decoder_params": {"nn_channels": [8, 32, 32, 3]},
}


def git_head(path):
    try:
        return subprocess.check_output(["git", "-C", path, "rev-parse", "HEAD"], text=True).strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def import_released(path, commit):
    head = git_head(path)
    if head is not None and head != commit:
        raise SystemExit(f"{path} is at {head}, expected {commit}")
    for name in [m for m in sys.modules if m.split(".")[0] in ("networks", "components", "common")]:
        del sys.modules[name]
    sys.path.insert(0, path)


def load_yaml(path):
    with open(path) as f:
        return yaml.safe_load(f)


def merge(base, over):
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def randomise(model, seed):
    """Random weights (the modules' own initialisers under `seed`), then random norm statistics and affines."""
    g = torch.Generator().manual_seed(seed + 1)
    for m in model.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.GroupNorm)):
            if m.weight is not None:
                m.weight.data = torch.rand(m.weight.shape, generator=g) + 0.5
                m.bias.data = torch.randn(m.bias.shape, generator=g) * 0.1
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.data = torch.randn(m.running_mean.shape, generator=g) * 0.1
            m.running_var.data = torch.rand(m.running_var.shape, generator=g) + 0.5
            m.num_batches_tracked.fill_(7)
    return model.eval()


def frames(store, keys):
    root = zarr.open(store, mode="r")
    return [root["samples"][k] for k in keys]


def take_points(s, n, rng):
    """Foreground points, one per 2.5 mm voxel (sparse_quantize), then n of them at random."""
    cls = s["point_cloud/cls"][:]
    pos = s["point_cloud/point"][:].astype(np.float32)[cls == 0]
    rgb = s["point_cloud/rgb"][:][cls == 0]
    nocs = s["point_cloud/nocs"][:].astype(np.float32)[cls == 0]
    _, idx = shims.sparse_quantize(torch.from_numpy(pos) / torch.tensor(VOXEL), return_index=True)
    idx = idx.numpy()
    sel = idx[rng.permutation(len(idx))[:n]]
    return pos[sel], (rgb[sel].astype(np.float32) / np.float32(255.0)), nocs[sel]


def mesh_queries(s, m, rng):
    """m random barycentric points on the frame's NOCS mesh."""
    verts = s["mesh/cloth_nocs_verts"][:].astype(np.float32)
    faces = s["mesh/cloth_faces_tri"][:]
    f = faces[rng.integers(0, len(faces), m)]
    u, v = rng.random(m, dtype=np.float32), rng.random(m, dtype=np.float32)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    w = 1 - u - v
    return (verts[f[:, 0]] * u[:, None] + verts[f[:, 1]] * v[:, None] + verts[f[:, 2]] * w[:, None]).astype(
        np.float32)


def voxel_coords(pos, b):
    """(batch, floor(p / voxel)) in float32, as the crate computes them."""
    c = np.floor(pos / np.float32(VOXEL)).astype(np.int64)
    return torch.from_numpy(np.concatenate([np.full((len(pos), 1), b, np.int64), c], 1))


def shapes(model):
    return {k: list(v.shape) for k, v in model.state_dict().items()}


# ------------------------------------------------------------------------------------------------------------------

def garmenttracking(repo, store, tensors, meta, manifest, ckpt_path):
    import_released(repo, GARMENTTRACKING_COMMIT)
    from networks.tracking_network import GarmentTrackingPipeline

    cfg = load_yaml(os.path.join(repo, "config", "train_tracking_default.yaml"))["garment_tracking_model"]
    torch.manual_seed(0)
    manifest["garmenttracking"] = shapes(GarmentTrackingPipeline(**cfg, batch_size=16))
    small = merge(cfg, REDUCED_GT)
    torch.manual_seed(1)
    model = randomise(GarmentTrackingPipeline(**small, batch_size=B), 1)
    meta["garmenttracking"] = json.dumps(small)

    rng = np.random.default_rng(0)
    pairs = [("00001_Tshirt_000000_000005", "00001_Tshirt_000000_000010"),
             ("00002_Tshirt_000001_000000", "00002_Tshirt_000001_000005")]
    cols = {k: [] for k in ["pos1", "rgb1", "nocs1", "pos2", "rgb2", "mesh_nocs", "coords1", "coords2"]}
    for b, (k1, k2) in enumerate(pairs):
        s1, s2 = frames(store, [k1, k2])
        p1, c1, n1 = take_points(s1, N_GT, rng)
        p2, c2, _ = take_points(s2, N_GT, rng)
        for name, v in [("pos1", p1), ("rgb1", c1), ("nocs1", n1), ("pos2", p2), ("rgb2", c2),
                        ("mesh_nocs", mesh_queries(s2, M_GT, rng))]:
            cols[name].append(torch.from_numpy(v))
        cols["coords1"].append(voxel_coords(p1, b))
        cols["coords2"].append(voxel_coords(p2, b))
    x = {k: torch.cat(v) for k, v in cols.items()}
    batch_idx = torch.arange(B).repeat_interleave(N_GT)
    data = {"feat1": x["rgb1"], "coords1": x["coords1"], "feat2": x["rgb2"], "coords2": x["coords2"],
            "y1": x["nocs1"], "y2": torch.zeros_like(x["nocs1"]), "pc_batch_idx1": batch_idx,
            "pc_batch_idx2": batch_idx, "pos1": x["pos1"], "pos2": x["pos2"],
            "surf_query_points2": x["mesh_nocs"]}

    seen = {}
    model.sparse_unet3d_encoder.register_forward_hook(
        lambda m, i, o: seen.setdefault("backbone", []).append(o[0].F))
    model.volume_agg.register_forward_hook(lambda m, i, o: seen.__setitem__("volume", o))
    with torch.no_grad():
        r = model(data, is_train=False)
    enc = r["encoder_result"]
    out = {
        "backbone1": seen["backbone"][0], "backbone2": seen["backbone"][1],
        "features": enc["x_frame2"], "logits": enc["logits_frame2"],
        "refined_logits": enc["refined_logits_frame2"], "refined_mesh_nocs": enc["refined_surf_query_points2"],
        "refined_nocs": enc["refined_pos_frame2"], "volume": seen["volume"],
        "unet": r["unet3d_result"]["out_feature_volume"], "warp": r["surface_decoder_result"]["out_features"],
    }
    for k in ["pos1", "rgb1", "nocs1", "pos2", "rgb2", "mesh_nocs"]:
        tensors[f"garmenttracking.in.{k}"] = x[k]
    for k, v in out.items():
        tensors[f"garmenttracking.out.{k}"] = v

    # A Lightning 1.4 checkpoint of the reduced model: what `Trainer.save_checkpoint` writes.
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    torch.save({
        "epoch": 3, "global_step": 120, "pytorch-lightning_version": "1.4.9",
        "state_dict": model.state_dict(), "callbacks": {},
        "optimizer_states": [opt.state_dict()], "lr_schedulers": [],
        # as a hydra run's `GarmentTrackingPipeline(batch_size=..., **cfg.garment_tracking_model)` leaves them:
        # each section an OmegaConf DictConfig
        "hparams_name": "kwargs",
        "hyper_parameters": dict({k: OmegaConf.create(v) if isinstance(v, dict) else v for k, v in small.items()},
                                 batch_size=B),
    }, ckpt_path)


def garmentnets(repo, store, tensors, meta, manifest, ckpt_path):
    import_released(repo, GARMENTNETS_COMMIT)
    import networks.pointnet2_nocs as p2
    from networks.conv_implicit_wnf import ConvImplicitWNFPipeline

    p2cfg = load_yaml(os.path.join(repo, "config", "train_pointnet2_default.yaml"))["model"]
    arch = {k: p2cfg[k] for k in ["feature_dim", "batch_norm", "dropout", "sa1_ratio", "sa1_r", "sa2_ratio",
                                  "sa2_r", "fp3_k", "fp2_k", "fp1_k", "symmetry_axis", "nocs_bins"]}
    cfg = load_yaml(os.path.join(repo, "config", "train_pipeline_default.yaml"))["conv_implicit_model"]
    cfg = {k: v for k, v in cfg.items() if k not in ("vis_per_items", "max_vis_per_epoch_train",
                                                      "max_vis_per_epoch_val")}
    torch.manual_seed(0)
    manifest["garmentnets_pointnet2"] = shapes(p2.PointNet2NOCS(**arch))
    manifest["garmentnets"] = shapes(ConvImplicitWNFPipeline(pointnet2_params=arch, **cfg))

    released_mlp = p2.MLP
    p2.MLP = lambda channels, batch_norm=True: released_mlp(REDUCED_GN_MLP[tuple(channels)], batch_norm)
    small = merge(cfg, REDUCED_GN)
    torch.manual_seed(2)
    model = ConvImplicitWNFPipeline(pointnet2_params=dict(arch, feature_dim=GN_FEATURE), **small)
    p2.MLP = released_mlp
    net = model.pointnet2_nocs
    lin = torch.nn.Linear
    net.lin1, net.lin2, net.lin3 = lin(16, 16), lin(16, GN_FEATURE), lin(GN_FEATURE, 192)
    net.global_lin1, net.global_lin2 = lin(GN_GLOBAL, GN_GLOBAL), lin(GN_GLOBAL, 192)
    randomise(model, 2)
    meta["garmentnets"] = json.dumps({"pointnet2": arch, "pointnet2_mlp": {str(list(k)): v for k, v in
                                                                            REDUCED_GN_MLP.items()},
                                      "feature_dim": GN_FEATURE, "global_dim": GN_GLOBAL, "pipeline": small})

    rng = np.random.default_rng(1)
    cols = {k: [] for k in ["pos", "rgb", "surf", "vol"]}
    for key in ["00001_Tshirt_000000_000010", "00002_Tshirt_000001_000005"]:
        (s,) = frames(store, [key])
        p, c, _ = take_points(s, N_GN, rng)
        cols["pos"].append(torch.from_numpy(p))
        cols["rgb"].append(torch.from_numpy(c))
        cols["surf"].append(torch.from_numpy(mesh_queries(s, Q_GN, rng)))
        cols["vol"].append(torch.from_numpy(rng.random((Q_GN, 3), dtype=np.float32)))
    x = {k: torch.cat(v) for k, v in cols.items()}
    batch_idx = torch.arange(B).repeat_interleave(N_GN)
    data = shims.Batch(x=x["rgb"], pos=x["pos"], batch=batch_idx,
                       volume_query_points=x["vol"].view(B, Q_GN, 3),
                       surf_query_points=x["surf"].view(B, Q_GN, 3))
    seen = {}
    model.volume_agg.register_forward_hook(lambda m, i, o: seen.__setitem__("volume", o))
    for name in ["sa1_module", "sa2_module", "sa3_module", "fp3_module", "fp2_module", "fp1_module"]:
        getattr(net, name).register_forward_hook(lambda m, i, o, name=name: seen.__setitem__(name, o[0]))
    shims.FPS_STARTS.clear()
    with torch.no_grad():
        r = model(data)
    p = r["pointnet2_result"]
    out = {
        "sa1": seen["sa1_module"], "sa2": seen["sa2_module"], "global": seen["sa3_module"],
        "fp3": seen["fp3_module"], "fp2": seen["fp2_module"], "fp1": seen["fp1_module"],
        "features": p["per_point_features"], "logits": p["per_point_logits"],
        "global_logits": p["global_logits"], "nocs": p["nocs_data"].pos,
        "confidence": p["nocs_data"].pred_confidence, "volume": seen["volume"],
        "unet": r["unet3d_result"]["out_feature_volume"],
        "wnf": r["volume_decoder_result"]["pred_volume_value"],
        "warp": r["surface_decoder_result"]["out_features"],
    }
    # fps draws its start rows at random (torch_cluster's default): SA1 then SA2, one per sample
    tensors["garmentnets.in.fps_starts"] = torch.tensor(shims.FPS_STARTS, dtype=torch.int64)
    for k in ["pos", "rgb"]:
        tensors[f"garmentnets.in.{k}"] = x[k]
    tensors["garmentnets.in.surf_queries"] = x["surf"]
    tensors["garmentnets.in.volume_queries"] = x["vol"]
    for k, v in out.items():
        tensors[f"garmentnets.out.{k}"] = v
    # A Lightning 1.4 checkpoint of the reduced stage-2 model, hyper-parameters as train_pipeline.py leaves them
    # (pointnet2_params a plain dict, the other sections OmegaConf DictConfigs).
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    hp = {k: OmegaConf.create(v) if isinstance(v, dict) else v for k, v in small.items()}
    torch.save({
        "epoch": 5, "global_step": 200, "pytorch-lightning_version": "1.4.9",
        "state_dict": model.state_dict(), "callbacks": {},
        "optimizer_states": [opt.state_dict()], "lr_schedulers": [],
        "hparams_name": "kwargs",
        "hyper_parameters": dict(hp, pointnet2_params=dict(arch, feature_dim=GN_FEATURE), batch_size=B),
    }, ckpt_path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--garmenttracking", default=os.environ.get("GARMENTTRACKING_REPO"))
    ap.add_argument("--garmentnets", default=os.environ.get("GARMENTNETS_REPO"))
    ap.add_argument("--vrfolding", default=os.path.join(HERE, "..", "..", "..", "shared", "fixtures", "vrfolding",
                                                        "vr_folding_mini.zarr", "Tshirt"))
    ap.add_argument("--out", default=os.path.join(HERE, "..", "..", "tests", "fixtures", "released"))
    a = ap.parse_args()
    if not a.garmenttracking or not a.garmentnets:
        ap.error("give --garmenttracking and --garmentnets (or GARMENTTRACKING_REPO / GARMENTNETS_REPO)")
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    shims.install()
    os.makedirs(a.out, exist_ok=True)
    tensors, meta, manifest = {}, {}, {}
    garmenttracking(a.garmenttracking, a.vrfolding, tensors, meta, manifest,
                    os.path.join(a.out, "garmenttracking-tiny.ckpt"))
    garmentnets(a.garmentnets, a.vrfolding, tensors, meta, manifest, os.path.join(a.out, "garmentnets-tiny.ckpt"))
    meta["garmenttracking_commit"] = GARMENTTRACKING_COMMIT
    meta["garmentnets_commit"] = GARMENTNETS_COMMIT
    meta["torch"] = torch.__version__
    # clones: the shared self-attention appears under two names, as in the released state dict
    tensors = {k: v.detach().clone().contiguous() for k, v in sorted(tensors.items())}
    # one metadata entry: safetensors writes a map's entries in no fixed order
    save_file(tensors, os.path.join(a.out, "golden.safetensors"),
              metadata={"golden": json.dumps(meta, sort_keys=True)})
    with open(os.path.join(a.out, "manifest.json"), "w") as f:
        json.dump({"garmenttracking_commit": GARMENTTRACKING_COMMIT, "garmentnets_commit": GARMENTNETS_COMMIT,
                   "state_dicts": manifest}, f, indent=1, sort_keys=True)
        f.write("\n")
    print("wrote", a.out, sum(v.numel() for v in tensors.values()), "values")


if __name__ == "__main__":
    main()
