"""An independent PyTorch implementation of the MuST model in `backbone/src`.

It reads a checkpoint folder (model.toml + safetensors) and computes the same outputs as the
Rust model: readout tokens, progress (MuST) and every head's normalised action chunk. It is
written from the architecture's description with torch.nn.functional only, so that the parity
test checks the Rust model against something that shares none of its code.
"""

import math
import tomllib
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file


def own_progress(meta):
    """Skills whose progress output is a part of its own (added by `must expand`), in order."""
    entries = meta.get("progress", {})
    return [s for s in meta["skills"] if entries.get(s, {}).get("part") == "own"]


def load(model_dir):
    """Return (config dict, model.toml dict, weights dict with 'backbone.', 'progress.',
    'progress/<name>.' and 'heads.<name>.' prefixes)."""
    model_dir = Path(model_dir)
    meta = tomllib.loads((model_dir / "model.toml").read_text())
    w = {f"backbone.{k}": v for k, v in load_file(model_dir / "backbone.safetensors").items()}
    if meta["policy"] == "must":
        w.update({f"progress.{k}": v for k, v in load_file(model_dir / "progress.safetensors").items()})
        for name in own_progress(meta):
            part = load_file(model_dir / "progress" / f"{name}.safetensors")
            w.update({f"progress/{name}.{k}": v for k, v in part.items()})
    for name in meta["heads"]:
        w.update({f"heads.{name}.{k}": v for k, v in load_file(model_dir / "heads" / f"{name}.safetensors").items()})
    return meta["config"], meta, w


def image_features(raw):
    raw = raw.float()
    b, _, h, wd = raw.shape
    height = raw[:, 0:1] / 255.0
    masks = (raw[:, 1:2] == torch.tensor([1.0, 2.0, 3.0]).view(1, 3, 1, 1)).float()
    xs = torch.linspace(-1.0, 1.0, wd).view(1, 1, 1, wd).expand(b, 1, h, wd)
    ys = torch.linspace(-1.0, 1.0, h).view(1, 1, h, 1).expand(b, 1, h, wd)
    return torch.cat([height, masks, xs, ys], 1)


def spatial_soft_argmax(x):
    b, c, h, wd = x.shape
    p = torch.softmax(x.reshape(b, c, h * wd), dim=-1)
    xs = torch.linspace(-1.0, 1.0, wd).view(1, wd).expand(h, wd).reshape(h * wd)
    ys = torch.linspace(-1.0, 1.0, h).view(h, 1).expand(h, wd).reshape(h * wd)
    return (p.unsqueeze(2) * torch.stack([xs, ys])).sum(-1).transpose(1, 2).reshape(b, 2 * c)


def object_cloud(x, edges):
    """From the stem input (image_features): mask area, mean (x, y, height), top height and
    the (x, y, height) covariance of the object's pixels, second moments scaled by 10; with
    edges also where the pixels end on x and y: mean -/+ sqrt(3 var), then the outermost
    pixels' coordinates (min x, max x, min y, max y), all zero with no object in view.
    Each kind of moment is one reduction over stacked channels, as in layers.rs."""
    b, _, h, wd = x.shape
    mask = x[:, 1:2]
    count = mask.sum((1, 2, 3))
    n = (count + 1e-6).unsqueeze(1)
    values = x[:, [4, 5, 0]]
    means = (mask * values).sum((2, 3)) / n
    d = values - means.view(b, 3, 1, 1)
    moments = (mask * (d[:, [0, 0, 1, 0, 1, 2]] * d[:, [0, 1, 1, 2, 2, 2]])).sum((2, 3)) / n
    signs = torch.tensor([-1.0, 1.0, -1.0, 1.0]).view(1, 4, 1, 1)
    extremes = (mask * torch.cat([x[:, 0:1], x[:, [4, 4, 5, 5]] * signs + 2.0], 1)).amax((2, 3))
    out = [(count * (10.0 / (h * wd))).unsqueeze(1), means, extremes[:, 0:1], moments * 10.0]
    if edges:
        seen = (count > 0).float().unsqueeze(1)
        spread = torch.sqrt(moments[:, [0, 2]] * 3.0 + 1e-12)
        centre = means[:, 0:2]
        out += [torch.stack([centre - spread, centre + spread], 2).reshape(b, 4) * seen,
                (extremes[:, 1:5] - 2.0) * signs.view(1, 4) * seen]
    return torch.cat(out, 1)


def stem(w, p, raw, edges):
    features = image_features(raw)
    x = F.relu(F.conv2d(features, w[p + "conv1.weight"], w[p + "conv1.bias"], stride=2, padding=2))
    mid = F.conv2d(x, w[p + "conv2.weight"], w[p + "conv2.bias"], stride=2, padding=1)
    keypoints = linear(w, p + "keypoints.", spatial_soft_argmax(mid * w[p + "keypoint_scale"])).unsqueeze(1)
    x = F.conv2d(F.relu(mid), w[p + "conv3.weight"], w[p + "conv3.bias"], stride=3, padding=0)
    cloud = linear(w, p + "cloud.", object_cloud(features, edges)).unsqueeze(1)
    return torch.cat([x.flatten(2).transpose(1, 2) + w[p + "pos"], keypoints, cloud], 1)


def linear(w, p, x):
    return F.linear(x, w[p + "weight"], w[p + "bias"])


def layer_norm(w, p, x):
    return F.layer_norm(x, (x.shape[-1],), w[p + "weight"], w[p + "bias"], 1e-5)


def blockwise_mask(task, obs, readout):
    t = task + obs + readout
    m = torch.full((t, t), float("-inf"))
    m[:task, :task] = 0.0
    m[task : task + obs, : task + obs] = 0.0
    m[task + obs :, :] = 0.0
    return m


def attention(w, p, x, mask, heads):
    b, t, d = x.shape
    dh = d // heads
    qkv = linear(w, p + "qkv.", x).view(b, t, 3, heads, dh).permute(2, 0, 3, 1, 4)
    q, k, v = qkv[0], qkv[1], qkv[2]
    att = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(dh) + mask, dim=-1)
    return linear(w, p + "proj.", (att @ v).transpose(1, 2).reshape(b, t, d))


GOAL_POOL = 12
GOAL_CLASS = 3


def goal_features(img):
    """A goal image [B, 2, H, W] -> [B, G]: the share of goal-patch pixels per 12-pixel square."""
    mask = (img[:, 1] == GOAL_CLASS).float().unsqueeze(1)
    return F.avg_pool2d(mask, GOAL_POOL, GOAL_POOL).flatten(1)


def backbone(cfg, w, pick, pack, proprio, goal, goal_image=None):
    p = "backbone."
    b = proprio.shape[0]
    task = F.embedding(goal, w[p + "words.weight"]) + w[p + "words_pos"]
    if cfg.get("goal_image", False):
        n = (cfg["image_height"] // GOAL_POOL) * (cfg["image_width"] // GOAL_POOL)
        features = torch.zeros(b, n) if goal_image is None else goal_features(goal_image)
        token = linear(w, p + "goal_image.", features) + w[p + "goal_image_pos"]
        task = torch.cat([task, token.unsqueeze(1)], 1)
    edges = cfg.get("cloud_edges", False)
    obs_pick = stem(w, p + "pick_stem.", pick, edges)
    obs_pack = stem(w, p + "pack_stem.", pack, edges)
    prop = (linear(w, p + "proprio.", proprio.float()) + w[p + "proprio_pos"]).unsqueeze(1)
    readouts = w[p + "readouts"].unsqueeze(0).expand(b, -1, -1)
    x = torch.cat([task, obs_pick, obs_pack, prop, readouts], 1)
    n_obs = obs_pick.shape[1] + obs_pack.shape[1] + 1
    mask = blockwise_mask(task.shape[1], n_obs, readouts.shape[1])
    for i in range(cfg["layers"]):
        lp = f"{p}layers.{i}."
        x = x + attention(w, lp + "attn.", layer_norm(w, lp + "ln1.", x), mask, cfg["heads"])
        h = F.gelu(linear(w, lp + "fc1.", layer_norm(w, lp + "ln2.", x)))
        x = x + linear(w, lp + "fc2.", h)
    return layer_norm(w, p + "ln.", x)


def pool(w, p, x, heads):
    b, r, d = x.shape
    dh = d // heads
    q = linear(w, p + "q.", w[p + "probe"].expand(b, 1, d)).view(b, 1, heads, dh).transpose(1, 2)
    kv = linear(w, p + "kv.", x).view(b, r, 2, heads, dh).permute(2, 0, 3, 1, 4)
    k, v = kv[0], kv[1]
    att = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(dh), dim=-1)
    out = (att @ v).transpose(1, 2).reshape(b, d)
    return layer_norm(w, p + "ln.", linear(w, p + "proj.", out))


def head_chunk(cfg, w, name, r):
    """One action head: pooling, a GELU hidden layer, the normalised chunk [B, H, A]."""
    hp = f"heads.{name}."
    hidden = F.gelu(linear(w, hp + "hidden.", pool(w, hp + "pool.", r, cfg["heads"])))
    out = linear(w, hp + "out.", hidden)
    return out.view(out.shape[0], cfg["chunk_len"], cfg["action_dim"])


def forward(cfg, meta, w, pick, pack, proprio, goal, goal_image=None):
    """Return (readouts, progress or None, {head: chunk}).

    Heads and progress outputs trained with the backbone read its readout tokens; a skill
    added by `must expand` has a progress output of its own (pool, GELU hidden layer, one
    output) and a head, both reading every output token."""
    tokens = backbone(cfg, w, pick, pack, proprio, goal, goal_image)
    r = tokens[:, -cfg["readouts"]:]
    progress = None
    if meta["policy"] == "must":
        parts = [torch.sigmoid(linear(w, "progress.out.", pool(w, "progress.pool.", r, cfg["heads"])))]
        for name in own_progress(meta):
            pp = f"progress/{name}."
            hidden = F.gelu(linear(w, pp + "hidden.", pool(w, pp + "pool.", tokens, cfg["heads"])))
            parts.append(torch.sigmoid(linear(w, pp + "out.", hidden)))
        progress = torch.cat(parts, 1)
    chunks = {}
    for name, entry in meta["heads"].items():
        source = tokens if entry.get("reads") == "tokens" else r
        chunks[name] = head_chunk(cfg, w, name, source)
    return r, progress, chunks
