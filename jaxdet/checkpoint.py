"""Export / import of a trained detector: config + class names (JSON) + weights (orbax), atomically.

Layout of a model directory::

    DIR/meta.json     {"format": "jaxdet-model", "version": 2, "config": {...ModelConfig...},
                       "num_classes": K, "class_names": [...K names...], "extra": {...},
                       "params_sha256": {"<array path>": "<digest>", ...}}
    DIR/params/       orbax StandardCheckpointer tree: every nnx.Param and nnx.BatchStat of the model

Reading checks what it reads (:func:`load_model`): meta.json's fields, the stored arrays' shapes (orbax's
metadata) against the model its config and class count describe, and every array's SHA-256 digest
(:mod:`jaxdet.integrity`) against ``params_sha256``; any mismatch is a ValueError naming the array.
Version-1 directories (no digests) still load, with a warning that nothing could be verified.

The directory is written under a temporary sibling name and renamed into place, so a reader sees either the
old model or the new one, never half of one (a crash leaves only a ``.tmp-*`` sibling). Resumable training
state (optimizer, step) is not here: that is jaxdet.train's orbax CheckpointManager.
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import nnx

FORMAT = "jaxdet-model"
VERSION = 2
_WEIGHTS = nnx.Any(nnx.Param, nnx.BatchStat)


def _checkpointer():
    """An orbax checkpointer for this process alone: a model export or import is a local file operation (in a
    ``jax.distributed`` run only process 0 exports), while orbax's default makes every process meet at
    barriers inside a save, so a save made by one process would wait for the others forever."""
    import orbax.checkpoint as ocp
    if jax.process_count() == 1:
        return ocp.StandardCheckpointer()
    me = jax.process_index()
    opts = ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me})
    return ocp.StandardCheckpointer(multiprocessing_options=opts)


def save_model(path, model, class_names, extra: dict[str, Any] | None = None) -> Path:
    """Write ``model`` (a jaxdet FasterRCNN) with its class names to directory ``path`` (replaced if present).

    class_names: K strings (K = model.num_classes, background excluded). extra: JSON-serialisable dict
    stored as meta["extra"] (e.g. training step, dataset). Returns the absolute path.
    Raises ValueError if the number of names is not K or ``extra`` is not JSON-serialisable.
    """
    from jaxdet.models.faster_rcnn import FasterRCNN

    if not isinstance(model, FasterRCNN):
        raise TypeError(f"save_model expects a jaxdet FasterRCNN, got {type(model).__name__}")
    names = [str(n) for n in class_names]
    if len(names) != model.num_classes:
        raise ValueError(f"{len(names)} class names for a model with num_classes={model.num_classes}")
    weights = nnx.to_pure_dict(nnx.state(model, _WEIGHTS))
    weights = jax.tree.map(lambda a: np.asarray(jax.device_get(a)), weights)
    meta = {"format": FORMAT, "version": VERSION, "config": model.config.to_dict(),
            "num_classes": model.num_classes, "class_names": names, "extra": extra or {},
            "params_sha256": _digests(weights)}
    try:
        meta_text = json.dumps(meta, indent=1)
    except TypeError as e:
        raise ValueError(f"save_model: extra is not JSON-serialisable: {e}") from None

    path = Path(path).absolute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:8]
    tmp = path.parent / f".{path.name}.tmp-{tag}"
    tmp.mkdir()
    try:
        ck = _checkpointer()
        ck.save(tmp / "params", weights)
        ck.wait_until_finished()
        (tmp / "meta.json").write_text(meta_text)
        old = None
        if path.exists():
            old = path.parent / f".{path.name}.old-{tag}"
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _materialize(leaf):
    """Concrete value for a non-weight leaf of an abstract model: PRNG keys from seed 0, zeros otherwise."""
    if isinstance(leaf, jax.ShapeDtypeStruct):
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            key = jax.random.key(0)
            return jax.random.split(key, leaf.shape) if leaf.shape else key
        return jax.numpy.zeros(leaf.shape, leaf.dtype)
    return leaf


def _digests(weights) -> dict[str, str]:
    """``{keystr(path): array_digest}`` of a pure-dict weight tree."""
    from jaxdet.integrity import array_digest

    return {jax.tree_util.keystr(k): array_digest(v) for k, v in jax.tree_util.tree_flatten_with_path(weights)[0]}


def read_meta(path) -> dict[str, Any]:
    """meta.json of a model directory, its fields checked: format, version, ``config`` (an object),
    ``num_classes`` (a positive int) and ``class_names`` (that many distinct strings).

    Raises FileNotFoundError for a missing one, ValueError naming the file and field for a foreign, unparsable
    or incomplete one."""
    p = Path(path) / "meta.json"
    if not p.is_file():
        raise FileNotFoundError(f"{path}: not a jaxdet model directory (no meta.json)")
    try:
        meta = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{p}: format {meta.get('format') if isinstance(meta, dict) else None!r}, "
                         f"expected {FORMAT!r}")
    if not isinstance(meta.get("version"), int) or meta["version"] > VERSION:
        raise ValueError(f"{p}: version {meta.get('version')!r} is not one this jaxdet reads (1..{VERSION})")
    if not isinstance(meta.get("config"), dict):
        raise ValueError(f"{p}: no model 'config' object")
    k, names = meta.get("num_classes"), meta.get("class_names")
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise ValueError(f"{p}: 'num_classes' must be a positive integer, got {k!r}")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"{p}: 'class_names' must be a list of {k} class-name strings, got "
                         f"{'nothing' if names is None else repr(names)[:80]}")
    if len(names) != k or len(set(names)) != k:
        raise ValueError(f"{p}: {len(names)} class names ({len(set(names))} distinct) for num_classes={k}")
    return meta


def _check_stored_shapes(path: Path, target) -> None:
    """The arrays orbax recorded under ``path/params`` against ``target`` (the pure-dict tree of the model
    meta.json describes): same paths, shapes and dtypes. Raises ValueError naming the first differences."""
    import orbax.checkpoint as ocp

    try:
        md = ocp.StandardCheckpointer().metadata(path / "params").item_metadata
        stored = dict(jax.tree_util.tree_flatten_with_path(md.tree if hasattr(md, "tree") else md)[0])
    except Exception as e:  # orbax raises assorted types for missing / unreadable metadata
        raise ValueError(f"{path}/params: orbax's metadata is unreadable ({type(e).__name__}: {e})") from e
    want = dict(jax.tree_util.tree_flatten_with_path(target)[0])
    ks = jax.tree_util.keystr
    bad = [f"{ks(k)} is not stored" for k in want if k not in stored]
    bad += [f"{ks(k)} is stored but not in the model" for k in stored if k not in want]
    bad += [f"{ks(k)}: stored {tuple(stored[k].shape)} {np.dtype(stored[k].dtype)}, the model needs "
            f"{tuple(v.shape)} {np.dtype(v.dtype)}" for k, v in want.items()
            if k in stored and (tuple(stored[k].shape) != tuple(v.shape)
                                or np.dtype(stored[k].dtype) != np.dtype(v.dtype))]
    if bad:
        raise ValueError(f"{path}: meta.json (config, num_classes) does not describe the stored weights; "
                         f"{len(bad)} arrays differ: {'; '.join(bad[:3])}")


def _check_digests(path: Path, meta: dict, restored) -> None:
    """Every restored array's digest against meta.json's ``params_sha256``; ValueError naming the ones that
    differ. A version-1 export (no digests) is let through with a warning."""
    import warnings

    want = meta.get("params_sha256")
    if want is None and meta["version"] < 2:
        warnings.warn(f"{path}: a version-1 export without parameter checksums; its weights are not verified",
                      stacklevel=3)
        return
    if not isinstance(want, dict):
        raise ValueError(f"{path}/meta.json: no 'params_sha256' digests of the parameters")
    got = _digests(restored)
    bad = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
    if bad:
        raise ValueError(f"{path}: {len(bad)} parameter arrays differ from the checksums in meta.json (e.g. "
                         f"{bad[:3]}): the files were altered or damaged after export; re-export or re-copy the model")


def load_model(path, **config_overrides: Any):
    """Read what save_model wrote. Returns (model, meta); the model is in eval mode.

    config_overrides replace ModelConfig fields that do not change parameter shapes (e.g. nms, dtype,
    rpn_post_nms_top_n_test, buckets). Raises FileNotFoundError, or ValueError when meta.json is incomplete
    (:func:`read_meta`), its config or class count does not describe the stored weights' shapes, or a stored
    array differs from its checksum.
    """
    from jaxdet.config import ModelConfig
    from jaxdet.models.faster_rcnn import FasterRCNN

    path = Path(path).absolute()
    meta = read_meta(path)
    try:
        cfg = ModelConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}/meta.json: its model config is invalid ({e})") from None
    if config_overrides:
        cfg = cfg.replace(**config_overrides)
    # Build abstractly (no random init: the weights come from disk), then materialise the rest (RNG streams).
    abstract = nnx.eval_shape(lambda: FasterRCNN(cfg, int(meta["num_classes"]), rngs=nnx.Rngs(0)))
    graphdef, state, rest = nnx.split(abstract, _WEIGHTS, ...)
    target = nnx.to_pure_dict(state)
    _check_stored_shapes(path, target)
    try:
        restored = _checkpointer().restore(path / "params", target)
    except Exception as e:  # orbax raises assorted types for a tree / shape mismatch or damaged files
        raise ValueError(f"{path}: stored weights are unreadable or do not match the model built from "
                         f"meta.json: {e}") from e
    _check_digests(path, meta, restored)
    nnx.replace_by_pure_dict(state, restored)
    rest = jax.tree.map(_materialize, rest)
    model = nnx.merge(graphdef, state, rest)
    model.eval()
    return model, meta
