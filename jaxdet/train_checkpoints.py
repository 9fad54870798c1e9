"""Resumable training state in an orbax ``CheckpointManager``, verified when it is read.

Each checkpoint ``WORKDIR/checkpoints/N`` holds two items: ``state``, the train state's leaves as a flat dict
of arrays, and ``meta``, JSON with the tree's leaf paths, the step, the run's bookkeeping and a SHA-256 digest
of every array (:mod:`jaxdet.integrity`). Reading one checks, in order: the JSON parses; the leaf paths are
this model's and optimizer's (else ValueError: another configuration, not damage); orbax's own metadata
(every array present with the template's shape and dtype); the restored arrays' digests; every float array
finite. A checkpoint failing any check is :class:`CheckpointDamaged`; :meth:`TrainCheckpoints.restore_newest`
reports it by name, moves it to ``WORKDIR/checkpoints.damaged/`` (kept for inspection, out of orbax's way)
and resumes from the newest intact one.
"""
from __future__ import annotations

import os
import shutil
import time

import jax
import numpy as np

from jaxdet.integrity import tree_digests

__all__ = ["CheckpointDamaged", "TrainCheckpoints", "leaf_paths"]


class CheckpointDamaged(ValueError):
    """A checkpoint that cannot be trusted (unreadable, truncated, a digest that differs, non-finite values);
    ``path`` names it."""

    def __init__(self, msg, path):
        super().__init__(msg)
        self.path = path


def leaf_paths(tree) -> list[str]:
    """``jax.tree_util.keystr`` of every leaf of ``tree``, in flattening order."""
    return [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _key(i: int) -> str:
    return f"l{i:05d}"


class TrainCheckpoints:
    """The train state of one workdir's run: ``save``, ``restore`` (verified), ``restore_newest`` (falls back past
    damaged checkpoints)."""

    def __init__(self, directory, keep):
        import orbax.checkpoint as ocp

        self.ocp = ocp
        self.directory = os.path.abspath(directory)
        self.mngr = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=int(keep), create=True),
            item_names=("state", "meta"))

    def latest_step(self):
        return self.mngr.latest_step()

    def path(self, step) -> str:
        return os.path.join(self.directory, str(int(step)))

    def save(self, step, tree, meta) -> None:
        """Write ``tree``'s leaves as checkpoint ``step`` with ``meta`` (JSON) plus leaf paths and digests."""
        leaves = jax.tree.leaves(tree)
        flat = {_key(i): x for i, x in enumerate(leaves)}
        meta = dict(meta, leaf_paths=leaf_paths(tree), step=int(step), sha256=tree_digests(leaves))
        self.mngr.save(int(step), args=self.ocp.args.Composite(
            state=self.ocp.args.StandardSave(flat), meta=self.ocp.args.JsonSave(meta)), force=True)

    def _read_meta(self, step) -> dict:
        try:
            meta = self.mngr.restore(step, args=self.ocp.args.Composite(meta=self.ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # orbax / json raise assorted types for a truncated or missing file
            raise CheckpointDamaged(f"checkpoint {self.path(step)}: its meta item is unreadable "
                                    f"({type(e).__name__}: {str(e)[:200]})", self.path(step)) from e
        if not isinstance(meta, dict) or not isinstance(meta.get("sha256"), list):
            raise CheckpointDamaged(f"checkpoint {self.path(step)}: its meta item lacks the arrays' digests "
                                    f"(damaged, or written by a jaxdet without them)", self.path(step))
        return meta

    def _check_orbax_metadata(self, step, leaves) -> None:
        """Every array orbax recorded for ``state`` has the template's shape and dtype."""
        where = self.path(step)
        try:
            md = self.ocp.StandardCheckpointer().metadata(os.path.join(where, "state")).item_metadata
            md = dict(md.tree if hasattr(md, "tree") else md)
        except Exception as e:
            raise CheckpointDamaged(f"checkpoint {where}: orbax's metadata of the state is unreadable "
                                    f"({type(e).__name__}: {str(e)[:200]})", where) from e
        for i, x in enumerate(leaves):
            m = md.get(_key(i))
            if m is None or tuple(m.shape) != tuple(x.shape) or np.dtype(m.dtype) != np.dtype(x.dtype):
                got = "missing" if m is None else f"{tuple(m.shape)} {np.dtype(m.dtype)}"
                raise CheckpointDamaged(f"checkpoint {where}: array {_key(i)} is {got} in orbax's metadata, "
                                        f"expected {tuple(x.shape)} {np.dtype(x.dtype)}", where)

    def restore(self, step, template, sharding):
        """The verified train state of checkpoint ``step`` shaped as ``template``, on ``sharding``; and its meta.

        Raises ValueError when the checkpoint is of another model / optimizer, :class:`CheckpointDamaged` when
        any check of the module docstring fails."""
        where = self.path(step)
        meta = self._read_meta(step)
        want = leaf_paths(template)
        if meta.get("leaf_paths") != want:
            raise ValueError(
                f"checkpoint step {step} in {self.directory} holds a different model/optimizer state "
                f"({len(meta.get('leaf_paths', []))} arrays vs {len(want)} expected); use a new --workdir or the "
                f"same preset/config as the run that wrote it")
        leaves, treedef = jax.tree.flatten(template)
        self._check_orbax_metadata(step, leaves)
        abstract = {_key(i): jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding) for i, x in enumerate(leaves)}
        try:
            got = self.mngr.restore(step, args=self.ocp.args.Composite(
                state=self.ocp.args.StandardRestore(abstract)))["state"]
        except Exception as e:
            raise CheckpointDamaged(f"checkpoint {where}: its arrays are unreadable "
                                    f"({type(e).__name__}: {str(e)[:200]})", where) from e
        out = [got[_key(i)] for i in range(len(leaves))]
        bad = [p for p, x, d in zip(want, out, meta["sha256"]) if tree_digests([x])[0] != d]
        if bad or len(meta["sha256"]) != len(out):
            raise CheckpointDamaged(f"checkpoint {where}: {len(bad)} arrays differ from the digests written with "
                                    f"them (e.g. {bad[:2]}): the files were altered after they were written", where)
        nonfinite = [p for p, x in zip(want, out)
                     if jax.numpy.issubdtype(x.dtype, jax.numpy.floating) and not bool(jax.numpy.isfinite(x).all())]
        if nonfinite:
            raise CheckpointDamaged(f"checkpoint {where}: non-finite values in {nonfinite[:2]}", where)
        return jax.tree.unflatten(treedef, out), meta

    def restore_newest(self, template, sharding, log):
        """``(state, meta, step)`` of the newest checkpoint that passes :meth:`restore`'s checks, or ``(None,
        None, 0)`` when none does (or there is none). Each damaged one on the way is reported through ``log`` by
        name and moved to ``checkpoints.damaged/``."""
        for step in sorted(self.mngr.all_steps(), reverse=True):
            try:
                state, meta = self.restore(step, template, sharding)
                return state, meta, int(step)
            except CheckpointDamaged as e:
                dest = self._quarantine(step)
                log(f"warning: {e}; moved to {dest}; trying the previous checkpoint")
        return None, None, 0

    def _quarantine(self, step) -> str:
        """Move checkpoint ``step`` to ``checkpoints.damaged/N-<time>`` and let orbax forget it (process 0 moves
        it; with several processes the others only skip it)."""
        if jax.process_index() != 0:
            return self.path(step) + " (left in place by this process)"
        root = self.directory.rstrip(os.sep) + ".damaged"
        os.makedirs(root, exist_ok=True)
        dest = os.path.join(root, f"{int(step)}-{time.strftime('%Y%m%d-%H%M%S')}")
        shutil.move(self.path(step), dest)
        self.mngr.reload()
        return dest

    def wait(self):
        self.mngr.wait_until_finished()

    def close(self):
        self.mngr.wait_until_finished()
        self.mngr.close()
