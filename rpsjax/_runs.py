"""Chunked runs: many samples in chunks, over the devices of one or several processes, with
running totals checkpointed (resumable with identical numbers) and a progress bar. The Monte
Carlo, calibration and workspace studies run on it."""

from __future__ import annotations

import dataclasses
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

from ._files import save_npz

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


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """Where a sampled study goes and how it runs, the same for :func:`rpsjax.montecarlo`,
    :func:`rpsjax.calibration_study` and :func:`rpsjax.workspace_study` (and the command's
    ``--out``, ``--resume``, ``--overwrite``, ``--no-progress``, ``--checkpoint-every``, ``--chunk``).

    Attributes:
      out: folder for the checkpoint (``state.npz``, written by process 0) and ``results.json``;
        None: nothing is written.
      resume: continue the run checkpointed in ``out`` (its settings must match).
      overwrite: start afresh in an ``out`` that holds a run (its checkpoint and samples go).
      progress: a progress bar on stderr (None: when stderr is a terminal).
      checkpoint_every: seconds between checkpoints (and one at the end).
      chunk: samples per chunk (None: the study's default), rounded up to the device count.
      devices: the devices to split each chunk over (None: the study's default).
    """

    out: str | None = None
    resume: bool = False
    overwrite: bool = False
    progress: bool | None = None
    checkpoint_every: float = 2.0
    chunk: int | None = None
    devices: tuple | None = None

    def __post_init__(self):
        if self.resume and self.out is None:
            raise ValueError("resume needs out, the folder of the run to continue")
        if self.resume and self.overwrite:
            raise ValueError("give resume or overwrite, not both")
        if self.chunk is not None and (not isinstance(self.chunk, (int, np.integer)) or self.chunk < 1):
            raise ValueError(f"chunk must be a positive integer, got {self.chunk!r}")
        if not self.checkpoint_every >= 0:
            raise ValueError(f"checkpoint_every must be at least 0 s, got {self.checkpoint_every}")
        if self.devices is not None:
            object.__setattr__(self, "devices", tuple(self.devices))

    def check_folder(self) -> None:
        """The folder rule, checked before any work: a folder holding a run needs ``resume`` or
        ``overwrite``."""
        if self.out and os.path.exists(os.path.join(self.out, STATE_FILE)) and not (self.resume or self.overwrite):
            raise ValueError(
                f"{self.out} already holds a run ({STATE_FILE}): continue it with resume=True (--resume), "
                "start it again with overwrite=True (--overwrite), or choose another folder"
            )

    def device_list(self) -> tuple:
        """The devices (default: ``jax.devices()``, every process's)."""
        return tuple(jax.devices()) if self.devices is None else self.devices


def run_settings(run: RunSettings | None) -> RunSettings:
    """``run``, or the default settings for None; its folder checked (:meth:`RunSettings.check_folder`)."""
    run = RunSettings() if run is None else run
    if not isinstance(run, RunSettings):
        raise ValueError(f"run must be an rpsjax.RunSettings, got {type(run).__name__}")
    run.check_folder()
    return run


class ChunkedRun:
    """A sampled study run chunk by chunk with running totals: the folder rules of its
    :class:`RunSettings`, the checkpoint of the totals every ``checkpoint_every`` seconds (atomic,
    by process 0), and the progress bar. Shared by the Monte Carlo, calibration and workspace
    studies.

    ``config``: the settings that must match on resume (JSON-able, hashed); ``totals``: the
    empty running totals (a dict of NumPy arrays), replaced by the checkpoint's on resume.
    """

    def __init__(self, run: RunSettings, config: dict, totals: dict, *, samples: int, chunk: int, label: str):
        run.check_folder()
        out, resume = run.out, run.resume
        self.out, self.samples, self.chunk = out, samples, chunk
        self.n_chunks = -(-samples // chunk)
        self.state_path = os.path.join(out, STATE_FILE) if out else None
        self.writer = jax.process_index() == 0
        self.checkpoint_every = run.checkpoint_every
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
        enabled = sys.stderr.isatty() if run.progress is None else run.progress
        self.bar = Progress(samples, min(self.done * chunk, samples), enabled, label)

    def save(self, done_chunks) -> None:
        if self.state_path and self.writer:
            save_npz(
                self.state_path, {"digest": np.array(self.digest), "done": np.array(done_chunks), **self.totals}, compressed=False
            )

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
