"""A shipped model's PyTorch weights, kept beside its graph in ``model_store/NAME/weights.pt``:
what ``export --from-store`` rebuilds the graph from and ``train --init model_store/NAME``
continues from, so no later machine depends on files outside the repository.

``weights_from_onnx`` recovers them from a graph when the original checkpoint is gone. The
exporter folds each BatchNorm into the Conv before it (``<conv>.weight`` and
``<conv>.weight_bias`` initializers), so every parameter is in the file, but the BatchNorm's
statistics and affine terms are merged. They are set back so that the eval-mode network is the
graph's function exactly, and ``recalibrate_batchnorm`` then gives every BatchNorm that trains on
batch statistics the statistics it sees on training data, so that train mode starts where eval
mode is and fine-tuning does not begin with a jump."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ..config import VariantConfig, get_variant
from ..manifest import Manifest
from ..net.model import DBStereo

WEIGHTS_FILE = "weights.pt"


def config_from_manifest(manifest: Manifest) -> VariantConfig:
    """The variant config the manifest recorded (stage settings included)."""
    saved = {k: tuple(v) if isinstance(v, list) else v for k, v in manifest.config.items() if k != "name"}
    return get_variant(manifest.config["name"], **saved)


def conv_bn_pairs(model: nn.Module) -> dict[str, str]:
    """BatchNorm name -> name of the Conv2d it normalises (the last Conv2d registered before it)."""
    pairs: dict[str, str] = {}
    last_conv: str | None = None
    for name, m in model.named_modules():
        if isinstance(m, nn.Conv2d):
            last_conv = name
        elif isinstance(m, nn.BatchNorm2d):
            if last_conv is None:
                raise ValueError(f"BatchNorm {name} follows no Conv2d")
            pairs[name] = last_conv
    return pairs


def weights_from_onnx(model_dir: str | Path) -> DBStereo:
    """The eval-mode DBStereo whose function is the folder's graph: folded Conv weights, each
    BatchNorm an identity plus the folded bias."""
    import onnx
    from onnx import numpy_helper

    model_dir = Path(model_dir)
    manifest = Manifest.read(model_dir / "model.json")
    model = DBStereo(config_from_manifest(manifest)).eval()
    model.network_view_sigma = manifest.network_view_sigma  # the folder's function smooths the views first
    graph = onnx.load(str(model_dir / manifest.file))
    inits = {i.name.removeprefix("model."): i for i in graph.graph.initializer if i.name.startswith("model.")}

    def tensor(key: str) -> torch.Tensor:
        if key not in inits:
            raise ValueError(f"{model_dir}: the graph has no initializer model.{key}")
        return torch.from_numpy(numpy_helper.to_array(inits[key]).copy())

    state = model.state_dict()
    bn_of_conv = {conv: bn for bn, conv in conv_bn_pairs(model).items()}
    new: dict[str, torch.Tensor] = {}
    for conv_name in (n for n, m in model.named_modules() if isinstance(m, nn.Conv2d)):
        new[f"{conv_name}.weight"] = tensor(f"{conv_name}.weight")
        bn = bn_of_conv.get(conv_name)
        if bn is None:
            if f"{conv_name}.bias" in state:
                new[f"{conv_name}.bias"] = tensor(f"{conv_name}.bias")
            continue
        bias = tensor(f"{conv_name}.weight_bias")
        eps = model.get_submodule(bn).eps
        new[f"{bn}.weight"] = torch.ones_like(bias)
        new[f"{bn}.bias"] = bias
        new[f"{bn}.running_mean"] = torch.zeros_like(bias)
        new[f"{bn}.running_var"] = torch.full_like(bias, 1.0 - eps)
    left = [k for k in state if k not in new and not k.endswith("num_batches_tracked")]
    if left:
        raise ValueError(f"{model_dir}: no value for {left[:5]}{'...' if len(left) > 5 else ''}")
    model.load_state_dict(new, strict=False)
    return model


@torch.no_grad()
def recalibrate_batchnorm(model: DBStereo, batches: list[tuple[torch.Tensor, torch.Tensor]]) -> int:
    """Give each BatchNorm that trains on batch statistics (the frozen trunk's do not) the
    per-channel mean and variance of its input over ``batches``, keeping the eval-mode function:
    y = (x - mu) / s * s + (b + mu) with s = sqrt(var + eps). Returns how many were set."""
    model.eval()
    frozen = set()
    if model.cfg.freeze_backbone_bn:
        frozen = {id(m) for m in model.features.backbone.modules()}
    sums: dict[str, list] = {}
    hooks = []
    for name, m in model.named_modules():
        if isinstance(m, nn.BatchNorm2d) and id(m) not in frozen:
            def hook(mod, inputs, _out, key=name):
                x = inputs[0].double()
                acc = sums.setdefault(key, [0.0, 0.0, 0])
                acc[0] = acc[0] + x.sum(dim=(0, 2, 3))
                acc[1] = acc[1] + (x * x).sum(dim=(0, 2, 3))
                acc[2] += x.numel() // x.shape[1]
            hooks.append(m.register_forward_hook(hook))
    try:
        for left, right in batches:
            model(left, right)
    finally:
        for h in hooks:
            h.remove()
    for key, (s, s2, n) in sums.items():
        bn = model.get_submodule(key)
        mean = s / n
        var = (s2 / n - mean * mean).clamp_min(0)
        # What the BatchNorm computes now (identity statistics) must stay what it computes.
        scale = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
        shift = bn.bias.double() - bn.running_mean.double() * scale
        std = torch.sqrt(var + bn.eps)
        bn.running_mean.copy_(mean)
        bn.running_var.copy_(var)
        bn.weight.copy_(scale * std)
        bn.bias.copy_(shift + scale * mean)
    return len(sums)


def save_store_weights(model: DBStereo, model_dir: str | Path, source: str) -> Path:
    """Write ``model_dir/weights.pt``: the state dict (no optimizer) and the variant config.
    Where the folder has a card, its config's ``backbone_antialias`` becomes the model's: the
    trunk's blur has no weights to say so, and the card's config is what an export and
    ``load_store_weights`` build."""
    path = Path(model_dir) / WEIGHTS_FILE
    torch.save({"model": model.state_dict(), "config": model.cfg.to_dict(), "source": source}, path)
    card = Path(model_dir) / "model.json"
    if card.exists():
        manifest = Manifest.read(card)
        manifest.config = {**manifest.config, "backbone_antialias": list(model.cfg.backbone_antialias)}
        manifest.write(card)
    return path


def load_store_weights(model_dir: str | Path) -> DBStereo:
    """The shipped model of ``model_dir`` in PyTorch, with the manifest's stage settings and the
    smoothing of the network's views: the function the folder serves, less the wide-range pass."""
    model_dir = Path(model_dir)
    path = model_dir / WEIGHTS_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: this model ships no PyTorch weights")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    manifest = Manifest.read(model_dir / "model.json")
    model = DBStereo(config_from_manifest(manifest))
    model.load_state_dict(ckpt["model"])
    model.network_view_sigma = manifest.network_view_sigma  # the views the folder's network sees
    return model.eval()
