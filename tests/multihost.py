"""Running a script as two JAX processes on localhost (``jax.distributed`` with a local
coordinator and Gloo CPU collectives), and as one process with two forced CPU devices."""

import os
import socket
import subprocess
import sys
import textwrap

#: The start of a script run by :func:`two_processes` / :func:`one_process`: its arguments are
#: ``processes pid port out``; with two processes it joins the coordinator.
PROLOGUE = textwrap.dedent("""
    import sys
    import jax
    processes, pid, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
    if processes > 1:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=processes, process_id=pid)
    if processes > 1 and pid > 0:
        # JAX writes the persistent compilation cache from process 0 only, and on the CPU a
        # program's cache key differs by process (the process's topology is hashed into it): process
        # 1 would compile every program on every run while process 0 waits at the next gather. Here
        # process 1 writes its own entries too (as process 0 would). Without the private hook (a
        # later JAX) it compiles as before: slower, with the same numbers.
        try:
            from jax._src import compiler as _compiler, distributed as _distributed
            _write = _compiler._cache_write
            def _cache_write(*args, **kwargs):
                _state = _distributed.global_state
                _pid, _state.process_id = _state.process_id, 0
                try:
                    return _write(*args, **kwargs)
                finally:
                    _state.process_id = _pid
            _compiler._cache_write = _cache_write
        except (ImportError, AttributeError):
            pass
""")


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _start_two(script, env, out):
    """Start processes 0 and 1 of ``script``; returns them and their outputs once both ended. Each
    writes to a file, not a pipe: read one pipe after the other, a process whose pipe filled
    would block while the other waited for it at jax.distributed's shutdown barrier."""
    port = str(_free_port())
    logs = [open(out / f"p{pid}.log", "w+") for pid in (0, 1)]
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), "2", str(pid), port, str(out / f"p{pid}")],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        for pid, log in zip((0, 1), logs)
    ]
    try:
        for p in procs:
            p.wait(timeout=400)
    finally:
        for p in procs:
            p.kill()  # (no effect on one that ended)
    outs = []
    for log in logs:
        log.seek(0)
        outs.append(log.read())
        log.close()
    return procs, outs


def two_processes(script, tmp_path):
    """Run ``script`` as processes 0 and 1 (one CPU device each; outputs under ``tmp_path / "p0"``,
    ``"p1"``). Returns the folder used and the two outputs; asserts both succeeded."""
    env = {**os.environ, "XLA_FLAGS": ""}
    procs, outs = _start_two(script, env, tmp_path)
    if any("Gloo context initialization failed" in o for o in outs):
        # jaxlib's Gloo rendezvous waits 30 s (not configurable) for the other process to reach
        # the first collective; on 2 cores shared with another test worker one process can lag
        # more while compiling. One more try, in fresh folders; the numbers are checked as ever.
        tmp_path = tmp_path / "again"
        tmp_path.mkdir()
        procs, outs = _start_two(script, env, tmp_path)
    assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-2000:] for o in outs)
    return tmp_path, outs


def one_process(script, out, devices: int = 2) -> str:
    """Run ``script`` as one process with ``devices`` forced CPU devices; returns its stdout."""
    one = subprocess.run(
        [sys.executable, str(script), "1", "0", "0", str(out)],  # (no coordinator)
        env={**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"},
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert one.returncode == 0, one.stderr[-2000:]
    return one.stdout
