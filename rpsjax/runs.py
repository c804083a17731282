"""Chunked runs: many samples in chunks, over the devices of one or several processes, with
running totals checkpointed (resumable with identical numbers) and a progress bar. The Monte
Carlo, calibration and workspace studies run on it."""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import sys
import time

import jax
import numpy as np
from jax.experimental import multihost_utils

from .files import save_npz

#: The checkpoint and the results of a run in its folder.
STATE_FILE = "state.npz"
RESULTS_FILE = "results.json"


class Progress:
    """A one-line progress bar on stderr: samples done, rate, time left."""

    def __init__(self, total, done=0, enabled=True, label="rpsjax montecarlo"):
        self.total, self.start_done, self.enabled, self.label = total, done, enabled, label
        self.t0 = self.last = None

    def update(self, done, force=False):
        now = time.perf_counter()
        if self.t0 is None:  # the rate counts from the first chunk done (after compilation)
            self.t0, self.last, self.start_done = now, now, done
        if not self.enabled or (now - self.last < 0.25 and not force):
            return
        self.last = now
        rate = (done - self.start_done) / (now - self.t0) if now > self.t0 else 0.0
        left = (self.total - done) / rate if rate > 0 else (0.0 if done >= self.total else float("inf"))
        eta = time.strftime("%H:%M:%S", time.gmtime(left)) if math.isfinite(left) else "--:--:--"
        width = 30
        fill = int(width * done / self.total)
        sys.stderr.write(
            f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] {done:,}/{self.total:,} samples {rate:,.0f}/s, {eta} left "
        )
        sys.stderr.flush()

    def close(self, done):
        if self.enabled:
            self.update(done, force=True)
            sys.stderr.write("\n")


def version() -> str:
    """The rpsjax version, recorded in result files."""
    from . import __version__

    return __version__


def _remove_run(out) -> None:
    """Delete a run's checkpoint, results and samples from ``out`` (before ``overwrite``)."""
    for name in (STATE_FILE, RESULTS_FILE):
        if os.path.exists(os.path.join(out, name)):
            os.unlink(os.path.join(out, name))
    samples = os.path.join(out, "samples")
    if os.path.isdir(samples):
        for name in os.listdir(samples):
            if name.startswith("chunk_") and name.endswith(".npz"):
                os.unlink(os.path.join(samples, name))


class ChunkedRun:
    """A sampled study run chunk by chunk with running totals: the folder rules (``resume``,
    ``overwrite``), the checkpoint of the totals every ``checkpoint_every`` seconds (atomic, by
    process 0), and the progress bar. Shared by :func:`montecarlo` and
    :func:`rpsjax.calibration_study`.

    ``config``: the settings that must match on resume (JSON-able, hashed); ``totals``: the
    empty running totals (a dict of NumPy arrays), replaced by the checkpoint's on resume.
    """

    def __init__(
        self,
        out,
        config: dict,
        totals: dict,
        *,
        samples: int,
        chunk: int,
        resume: bool,
        overwrite: bool,
        progress,
        checkpoint_every: float,
        label: str,
    ):
        self.check_folder(out, resume, overwrite)
        self.out, self.samples, self.chunk = out, samples, chunk
        self.n_chunks = -(-samples // chunk)
        self.state_path = os.path.join(out, STATE_FILE) if out else None
        self.writer = jax.process_index() == 0
        self.checkpoint_every = checkpoint_every
        self.digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()
        self.totals, self.done = totals, 0
        if self.state_path and os.path.exists(self.state_path) and not resume and self.writer:
            _remove_run(out)  # overwrite (check_folder refused the rest)
        if out and self.state_path:
            os.makedirs(out, exist_ok=True)
            if os.path.exists(self.state_path):
                with np.load(self.state_path) as st:
                    if str(st["digest"]) != self.digest:
                        raise ValueError(
                            f"{self.state_path}: the checkpointed run has different settings; resume "
                            "with the same spec, geometry, configurations, samples, seed and chunk"
                        )
                    self.done = int(st["done"])
                    self.totals = {k: st[k] for k in totals}
        enabled = sys.stderr.isatty() if progress is None else progress
        self.bar = Progress(samples, min(self.done * chunk, samples), enabled, label)

    @staticmethod
    def check_folder(out, resume: bool, overwrite: bool) -> None:
        """The folder rules, checked before any work: a folder holding a run needs ``resume``
        or ``overwrite``; ``resume`` needs a folder."""
        if resume and out is None:
            raise ValueError("resume needs out, the folder of the run to continue")
        if resume and overwrite:
            raise ValueError("give resume or overwrite, not both")
        if out and os.path.exists(os.path.join(out, STATE_FILE)) and not (resume or overwrite):
            raise ValueError(
                f"{out} already holds a run ({STATE_FILE}): continue it with resume=True (--resume), "
                "start it again with overwrite=True (--overwrite), or choose another folder"
            )

    def save(self, done_chunks) -> None:
        if self.state_path and self.writer:
            save_npz(self.state_path, digest=np.array(self.digest), done=np.array(done_chunks), **self.totals)

    def run(self, dispatch, collect) -> dict:
        """``dispatch(i)`` starts chunk ``i`` (JAX dispatches asynchronously: the next chunk runs
        while the host folds this one); ``collect(i, started)`` folds it into :attr:`totals`."""
        last_save = time.perf_counter()
        pending = dispatch(self.done) if self.done < self.n_chunks else None
        for i in range(self.done, self.n_chunks):
            started = pending
            pending = dispatch(i + 1) if i + 1 < self.n_chunks else None
            collect(i, started)
            now = time.perf_counter()
            if i + 1 == self.n_chunks or now - last_save >= self.checkpoint_every:
                self.save(i + 1)
                last_save = now
            self.bar.update(min((i + 1) * self.chunk, self.samples))
        self.bar.close(self.samples)
        return self.totals


def chunk_size(chunk: int | None, default: int, samples: int, devices: int) -> int:
    """Samples per chunk: ``chunk`` (None: ``default``), at most ``samples``, rounded up to a
    multiple of the number of ``devices``."""
    return -(-min(int(default if chunk is None else chunk), samples) // devices) * devices


def gather_function():
    """How a chunk's sharded outputs reach the host: on several processes every process gets the
    whole global arrays (per-device results stacked along the devices, in the order of one host)."""
    if jax.process_count() > 1:
        return functools.partial(multihost_utils.process_allgather, tiled=True)
    return jax.device_get
