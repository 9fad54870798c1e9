"""Export / import of a trained detector: config + class names (JSON) + weights (orbax), atomically.

Layout of a model directory::

    DIR/meta.json     {"format": "jaxdet-model", "version": 1, "config": {...ModelConfig...},
                       "num_classes": K, "class_names": [...K names...], "extra": {...}}
    DIR/params/       orbax StandardCheckpointer tree: every nnx.Param and nnx.BatchStat of the model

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
VERSION = 1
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
    meta = {"format": FORMAT, "version": VERSION, "config": model.config.to_dict(),
            "num_classes": model.num_classes, "class_names": names, "extra": extra or {}}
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
        weights = nnx.to_pure_dict(nnx.state(model, _WEIGHTS))
        weights = jax.tree.map(lambda a: np.asarray(jax.device_get(a)), weights)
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


def read_meta(path) -> dict[str, Any]:
    """meta.json of a model directory. Raises FileNotFoundError / ValueError for a missing or foreign one."""
    p = Path(path) / "meta.json"
    if not p.is_file():
        raise FileNotFoundError(f"{path}: not a jaxdet model directory (no meta.json)")
    meta = json.loads(p.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{p}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if int(meta.get("version", -1)) > VERSION:
        raise ValueError(f"{p}: version {meta['version']} is newer than this jaxdet ({VERSION})")
    return meta


def load_model(path, **config_overrides: Any):
    """Read what save_model wrote. Returns (model, meta); the model is in eval mode.

    config_overrides replace ModelConfig fields that do not change parameter shapes (e.g. nms, dtype,
    rpn_post_nms_top_n_test, buckets). Raises FileNotFoundError, or ValueError when stored weights do not
    match the configured model's shapes.
    """
    from jaxdet.config import ModelConfig
    from jaxdet.models.faster_rcnn import FasterRCNN

    path = Path(path).absolute()
    meta = read_meta(path)
    cfg = ModelConfig.from_dict(meta["config"])
    if config_overrides:
        cfg = cfg.replace(**config_overrides)
    # Build abstractly (no random init: the weights come from disk), then materialise the rest (RNG streams).
    abstract = nnx.eval_shape(lambda: FasterRCNN(cfg, int(meta["num_classes"]), rngs=nnx.Rngs(0)))
    graphdef, state, rest = nnx.split(abstract, _WEIGHTS, ...)
    target = nnx.to_pure_dict(state)
    try:
        restored = _checkpointer().restore(path / "params", target)
    except Exception as e:  # orbax raises assorted types for a tree / shape mismatch
        raise ValueError(f"{path}: stored weights do not match the model built from meta.json: {e}") from e
    nnx.replace_by_pure_dict(state, restored)
    rest = jax.tree.map(_materialize, rest)
    model = nnx.merge(graphdef, state, rest)
    model.eval()
    return model, meta
