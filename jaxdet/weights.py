"""Import torchvision's ImageNet VGG16 / VGG16-BN weights into a jaxdet model, in place.

Accepted files (the state dict of ``torchvision.models.vgg16()`` / ``vgg16_bn()``, whole or ``features.*``):

* ``.pth`` / ``.pt``: read with ``torch.load(path, map_location="cpu", weights_only=True)`` (a weights file
  never runs code); needs torch.
* ``.npz``: ``np.savez(path, **{k: v.numpy() for k, v in state_dict.items()})``; loaded with
  ``allow_pickle=False``. This is the no-torch path: only NumPy is needed.
* ``.safetensors``: only when the optional ``safetensors`` package is importable (it is not a jaxdet
  dependency); otherwise convert to .npz.

Key mapping (torchvision -> jaxdet): the 13 convs ``features.{0,2,5,7,10,12,14,17,19,21,24,26,28}`` (vgg16)
or ``features.{0,3,7,10,14,17,20,24,27,30,34,37,40}`` with BatchNorm at index + 1 (vgg16_bn) -> backbone
conv1_1 ... conv5_3; conv weights [O,I,kh,kw] -> [kh,kw,I,O]. ``classifier.0`` / ``classifier.3`` (fc6 /
fc7) initialise the 2fc head's fc6 / fc7 when their shapes match (fc6's rows are permuted from torch's
(C, 7, 7) flatten order to jaxdet's (7, 7, C)); ``classifier.6`` (the 1000-way ImageNet layer) is unused.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxdet.config import VGG16_LAYERS

_PLAIN_IDX = (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)
_BN_IDX = (0, 3, 7, 10, 14, 17, 20, 24, 27, 30, 34, 37, 40)


def read_state_dict(path) -> dict[str, np.ndarray]:
    """{key: float32 ndarray} from a .pth/.pt, .npz or .safetensors file. Raises ValueError (suffix),
    ImportError (torch / safetensors missing), FileNotFoundError."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    suffix = path.suffix.lower()
    if suffix in (".pth", ".pt"):
        try:
            import torch
        except ImportError:
            raise ImportError(f"{path}: reading .pth needs torch; convert to .npz (np.savez) to load without "
                              "it") from None
        sd = torch.load(str(path), map_location="cpu", weights_only=True)
        if hasattr(sd, "state_dict"):
            sd = sd.state_dict()
        if not isinstance(sd, dict):
            raise ValueError(f"{path}: expected a state dict, found {type(sd).__name__}")
        return {k: v.detach().float().numpy() for k, v in sd.items() if hasattr(v, "numpy")}
    if suffix == ".npz":
        with np.load(str(path), allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    if suffix == ".safetensors":
        try:
            from safetensors.numpy import load_file
        except ImportError:
            raise ImportError(f"{path}: the optional 'safetensors' package is not installed; convert the "
                              "file to .npz to load it without torch") from None
        return dict(load_file(str(path)))
    raise ValueError(f"{path}: unknown weights format {suffix!r}; expected .pth, .pt, .npz or .safetensors")


def _shape(param) -> tuple[int, ...]:
    return tuple(param.get_value().shape)


def _assign(param, value: np.ndarray) -> None:
    # set_value (not param[...] = v) so an abstract model from nnx.eval_shape can be filled too
    param.set_value(jnp.asarray(value, param.get_value().dtype))


def load_imagenet_vgg16(model, path, *, load_head: bool = True) -> dict[str, Any]:
    """Load torchvision VGG16(-BN) weights from ``path`` into ``model.backbone`` (and fc6/fc7), in place.

    model: a jaxdet FasterRCNN (or anything with ``.backbone``, a jaxdet VGG16, and optionally
    ``.box_head``). The file's kind must match the model's norm: a vgg16_bn file needs norm="batch", a plain
    one norm="none"/"group" (GroupNorm layers keep their init). Convs removed by ``drop_convs`` or not built
    (a conv4_3-only model) are skipped and listed.
    The model may be abstract (``nnx.eval_shape``): a plain VGG16 trunk is then filled completely, with no
    random initialisation spent on it.
    Returns {"loaded": [model layer names], "skipped": [file keys not used], "head": [fc layers loaded]}.
    Raises ValueError naming missing keys, unexpected keys, or every shape mismatch (e.g. width != 1).
    """
    sd = read_state_dict(path)
    backbone = getattr(model, "backbone", model)
    is_bn = any(k.endswith("running_mean") for k in sd)
    norm = None
    first = next(iter(backbone.layers.values()))
    if first.norm is not None:
        norm = "batch" if hasattr(first.norm, "mean") else "group"
    if is_bn and norm != "batch":
        raise ValueError(f"{path}: a vgg16_bn file (BatchNorm keys) for a model with norm={norm or 'none'!r}; "
                         "build with norm='batch'")
    if not is_bn and norm == "batch":
        raise ValueError(f"{path}: a plain vgg16 file (no BatchNorm keys) for a model with norm='batch'")
    idx = _BN_IDX if is_bn else _PLAIN_IDX

    expected: dict[str, tuple[str, str, str]] = {}  # file key -> (layer, module, param)
    for name, i in zip(VGG16_LAYERS, idx):
        expected[f"features.{i}.weight"] = (name, "conv", "kernel")
        expected[f"features.{i}.bias"] = (name, "conv", "bias")
        if is_bn:
            for tk, fk in (("weight", "scale"), ("bias", "bias"), ("running_mean", "mean"),
                           ("running_var", "var")):
                expected[f"features.{i + 1}.{tk}"] = (name, "norm", fk)
    ignorable = {f"features.{i + 1}.num_batches_tracked" for i in idx} if is_bn else set()
    head_keys = {f"classifier.{j}.{p}" for j in (0, 3, 6) for p in ("weight", "bias")}

    unexpected = sorted(k for k in sd if k not in expected and k not in ignorable and k not in head_keys)
    if unexpected:
        raise ValueError(f"{path}: unexpected keys {unexpected[:20]}{' ...' if len(unexpected) > 20 else ''} "
                         "(not a torchvision vgg16 / vgg16_bn state dict)")
    missing = sorted(k for k in expected if k not in sd)
    if missing:
        raise ValueError(f"{path}: missing keys {missing[:20]}{' ...' if len(missing) > 20 else ''}")

    updates: list[tuple[Any, np.ndarray, str]] = []
    loaded, skipped = set(), []
    for key, (layer, mod, pname) in expected.items():
        if layer not in backbone.layers:
            skipped.append(key)
            continue
        value = sd[key].astype(np.float32)
        if pname == "kernel":
            value = value.transpose(2, 3, 1, 0)
        param = getattr(getattr(backbone.layers[layer], mod), pname)
        updates.append((param, value, key))
        loaded.add(layer)

    head_loaded: list[str] = []
    box_head = getattr(model, "box_head", None)
    if load_head and box_head is not None and getattr(box_head, "kind", None) in ("2fc", "1fc"):
        fc6, fc7 = box_head.fc6, box_head.fc7
        if "classifier.0.weight" in sd:
            w = sd["classifier.0.weight"].astype(np.float32)  # [4096, C*s*s], (c, h, w) order
            c = model.feature_channels
            s = int(round((w.shape[1] / max(c, 1)) ** 0.5))
            if s * s * c == w.shape[1] and (w.shape[1], w.shape[0]) == _shape(fc6.kernel):
                w = w.reshape(w.shape[0], c, s, s).transpose(2, 3, 1, 0).reshape(s * s * c, w.shape[0])
                updates += [(fc6.kernel, w, "classifier.0.weight"),
                            (fc6.bias, sd["classifier.0.bias"].astype(np.float32), "classifier.0.bias")]
                head_loaded.append("fc6")
            else:
                skipped += ["classifier.0.weight", "classifier.0.bias"]
        if fc7 is not None and "classifier.3.weight" in sd and \
                sd["classifier.3.weight"].T.shape == _shape(fc7.kernel):
            updates += [(fc7.kernel, sd["classifier.3.weight"].astype(np.float32).T, "classifier.3.weight"),
                        (fc7.bias, sd["classifier.3.bias"].astype(np.float32), "classifier.3.bias")]
            head_loaded.append("fc7")
        elif "classifier.3.weight" in sd:
            skipped += ["classifier.3.weight", "classifier.3.bias"]
    skipped += sorted(k for k in sd if k in head_keys and k.split(".")[1] == "6")
    if not head_loaded:
        skipped += sorted(k for k in sd if k in head_keys and k.split(".")[1] in ("0", "3") and k not in skipped)

    # Check every shape before writing anything, so a failed import leaves the model untouched.
    shape_errors = [f"{key}: file {tuple(value.shape)} vs model {_shape(param)}"
                    for param, value, key in updates if tuple(value.shape) != _shape(param)]
    if shape_errors:
        raise ValueError(f"{path}: shape mismatch (is the model's width 1?): " + "; ".join(shape_errors[:13]))
    for param, value, _ in updates:
        _assign(param, value)
    return {"loaded": [n for n in VGG16_LAYERS if n in loaded], "skipped": sorted(set(skipped)),
            "head": head_loaded}
