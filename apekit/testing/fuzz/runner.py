"""Run one fuzz input the way a user's pipeline would, in a forked child with limits.

:class:`Runner` starts a *zygote* (``python -m apekit.testing.fuzz.runner``): a process that
imports numpy, torch, pyarrow and apekit's data layer once and then forks one child per case,
so each case costs a fork instead of a 2-second import. The child sets ``RLIMIT_AS`` to the
address space it was forked with plus a budget (``memory_bytes``, default 2 GiB: what a case
may add, so that the libraries' own mappings — torch, pyarrow, numba's compiler — do not eat
into it), ``RLIMIT_CORE`` 0 and a CPU limit, enables ``faulthandler`` and runs :func:`pipeline`:

1. ``apekit.data.sources.iter_scenarios(path)`` over every scenario;
2. ``apekit.data.cache_build.load_or_build(path, "unitraj-mtr", workers=1)`` into a
   temporary cache (the in-process build path, store saved and loaded again);
3. every sample assembled into batches of 128 (:class:`apekit.data.dataset.SampleDataset`)
   and every float tensor checked finite.

The zygote waits at most ``timeout_s`` wall-clock seconds, then kills the child. Outcomes
(:data:`OUTCOMES`): ``ok``, ``typed`` (an :class:`apekit.errors.DataError`), ``untyped`` (any
other exception), ``memory`` (``MemoryError``), ``timeout``, ``signal`` (the child died, e.g. a
segfault) and ``nan`` (a batch holds NaN/inf). With ``cli=True`` the child then runs
``apekit data inspect PATH --deep`` in-process and checks what a user would see: exit 0 when
the pipeline was ok, else exit 2 with exactly one line on stderr naming the file.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from typing import Any, Dict, Optional

OUTCOMES = ("ok", "typed", "untyped", "memory", "timeout", "signal", "nan")
#: Outcomes the campaign counts as failures (``memory`` too: a typed refusal is the goal).
BAD_OUTCOMES = ("untyped", "memory", "timeout", "signal", "nan")

BATCH = 128
_APEKIT_DIR = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@dataclass
class Result:
    outcome: str
    error_type: str = ""
    message: str = ""
    where: str = ""  # innermost apekit frame: ``apekit/x/y.py:function:line``
    stage: str = ""
    traceback: str = ""
    seconds: float = 0.0
    located: bool = True  # typed errors: names a file
    samples: int = 0
    cli: str = ""  # "" (not checked), "ok", or what is wrong with `apekit data inspect`
    cause: str = ""  # typed errors: the non-apekit exception a boundary mapped, if any

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "Result":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


# ------------------------------------------------------------------ the child's work


def _innermost_apekit(tb_frames) -> str:
    where = ""
    for fs in tb_frames:
        fn = os.path.abspath(fs.filename)
        if fn.startswith(_APEKIT_DIR + os.sep) and os.sep + "testing" + os.sep + "fuzz" not in fn:
            where = f"{os.path.relpath(fn, os.path.dirname(_APEKIT_DIR))}:{fs.name}:{fs.lineno}"
    return where


def _failure(outcome: str, err: BaseException, stage: str) -> Dict[str, Any]:
    frames = traceback.extract_tb(err.__traceback__)
    tb = "".join(traceback.format_exception(type(err), err, err.__traceback__)[-40:])
    return dict(outcome=outcome, error_type=f"{type(err).__module__}.{type(err).__qualname__}",
                message=str(err)[:600], where=_innermost_apekit(frames), stage=stage, traceback=tb[-6000:])


def _mapped_cause(err: BaseException, typed: type) -> str:
    """The first non-apekit exception a typed error was raised ``from`` (its type name), or ""."""
    seen = 0
    e: Optional[BaseException] = err
    while e is not None and seen < 20:
        seen += 1
        c = e.__cause__
        if c is not None:
            if not isinstance(c, typed):
                return f"{type(c).__module__}.{type(c).__qualname__}"
            e = c
        else:
            e = e.__context__ if isinstance(e.__context__, typed) else None
    return ""


def pipeline(path: str, cache_dir: str) -> Dict[str, Any]:
    """What a user's training pipeline does with ``path``; returns a result dict."""
    import warnings

    import torch

    from apekit.data.cache_build import load_or_build
    from apekit.data.dataset import SampleDataset
    from apekit.data.sources import iter_scenarios
    from apekit.errors import DataError

    stage = "read"
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for _ in iter_scenarios(path):
                pass
            stage = "build"
            store = load_or_build(path, "unitraj-mtr", cache_dir=cache_dir, workers=1, progress=False)
            stage = "batch"
            ds = SampleDataset(store)
            for start in range(0, len(ds), BATCH):
                batch = ds.batch(list(range(start, min(len(ds), start + BATCH))))
                for key, v in batch["input_dict"].items():
                    if isinstance(v, torch.Tensor) and v.is_floating_point() and not torch.isfinite(v).all():
                        n_bad = int((~torch.isfinite(v)).sum())
                        return dict(outcome="nan", stage=stage, samples=len(ds),
                                    message=f"{key}: {n_bad} non-finite value(s) in samples {start}..",
                                    seconds=time.perf_counter() - t0)
        return dict(outcome="ok", samples=len(ds), seconds=time.perf_counter() - t0)
    except DataError as err:
        res = _failure("typed", err, stage)
        res["located"] = err.file is not None
        res["cause"] = _mapped_cause(err, DataError)
        res["traceback"] = ""
    except MemoryError as err:
        res = _failure("memory", err, stage)
    except Exception as err:  # noqa: BLE001 - classifying every escape is the point
        res = _failure("untyped", err, stage)
    res["seconds"] = time.perf_counter() - t0
    return res


def check_cli(path: str, outcome: str) -> str:
    """Run ``apekit data inspect PATH --deep``; "ok" or what a user would see that is wrong."""
    import contextlib
    import io

    from apekit import cli

    out, err = io.StringIO(), io.StringIO()
    argv = ["data", "inspect", path] + (["--deep"] if hasattr(cli, "_deep_check") else [])
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = cli.main(argv)
    except SystemExit as e:  # argparse
        rc = e.code
    except BaseException as e:  # noqa: BLE001
        return f"raised {type(e).__name__}: {str(e)[:200]}"
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    if outcome == "ok":
        return "ok" if rc == 0 else f"exit {rc} on a good file: {lines[:1]}"
    if rc != 2:
        return f"exit {rc}, expected 2 ({len(lines)} stderr line(s))"
    if len(lines) != 1:
        return f"{len(lines)} stderr lines, expected 1: {lines[:2]}"
    if path not in lines[0]:
        return f"stderr does not name the file: {lines[0][:200]}"
    if out.getvalue().strip():
        return "printed to stdout before the error"
    return "ok"


def _address_space_bytes() -> int:
    """This process's virtual address space (``VmSize`` of ``/proc/self/status``; 0 where there is
    none, so that the budget is then the whole limit)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _child(req: Dict[str, Any], w: int) -> None:
    """In the forked child: limits, then the pipeline; results written to ``w`` as lines."""
    import faulthandler
    import resource

    mem = _address_space_bytes() + int(req["memory_bytes"])
    resource.setrlimit(resource.RLIMIT_AS, (mem, mem))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    cpu = int(req["timeout_s"]) * 3 + 5
    resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 5))
    log = os.open(os.path.join(req["workdir"], "child.log"), os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    os.dup2(log, 1)
    os.dup2(log, 2)
    fault = open(os.path.join(req["workdir"], "fault.txt"), "w")
    faulthandler.enable(file=fault)
    os.environ["APEKIT_CACHE"] = req["cache_dir"]
    res = pipeline(req["path"], req["cache_dir"])
    os.write(w, (json.dumps(res) + "\n").encode())
    if req.get("cli"):
        import shutil

        shutil.rmtree(req["cache_dir"], ignore_errors=True)
        verdict = check_cli(req["path"], res["outcome"])
        os.write(w, (json.dumps({"cli": verdict}) + "\n").encode())


def _read_line(r: int, buf: bytearray, deadline: float) -> Optional[bytes]:
    """One line from fd ``r`` before ``deadline`` (None on timeout, b"" on EOF)."""
    while b"\n" not in buf:
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        ready, _, _ = select.select([r], [], [], left)
        if not ready:
            return None
        chunk = os.read(r, 1 << 16)
        if not chunk:
            return b""
        buf += chunk
    line, _, rest = bytes(buf).partition(b"\n")
    buf[:] = rest
    return line


def _signal_where(workdir: str) -> str:
    try:
        text = open(os.path.join(workdir, "fault.txt")).read()
    except OSError:
        return ""
    return text[-4000:]


def run_forked(req: Dict[str, Any]) -> Dict[str, Any]:
    """Fork a child for one request and classify how it ended (the zygote's loop body)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - runs in the child
        os.close(r)
        code = 0
        try:
            _child(req, w)
        except BaseException:  # noqa: BLE001
            code = 3
        os._exit(code)
    os.close(w)
    t0 = time.monotonic()
    buf = bytearray()
    res: Optional[Dict[str, Any]] = None
    killed = False
    try:
        line = _read_line(r, buf, t0 + float(req["timeout_s"]))
        if line is None:
            os.kill(pid, signal.SIGKILL)
            killed = True
            res = dict(outcome="timeout", message=f"no result after {req['timeout_s']} s")
        elif line:
            res = json.loads(line)
            if req.get("cli"):
                cl = _read_line(r, buf, time.monotonic() + float(req["timeout_s"]))
                if cl is None:
                    os.kill(pid, signal.SIGKILL)
                    killed = True
                    res["cli"] = "apekit data inspect --deep ran past the time limit"
                elif cl:
                    res["cli"] = json.loads(cl)["cli"]
                else:
                    res["cli"] = "apekit data inspect died (signal or abort)"
    finally:
        os.close(r)
    _, status = os.waitpid(pid, 0)
    if res is None:
        if os.WIFSIGNALED(status) and not killed:
            sig = signal.Signals(os.WTERMSIG(status)).name
            res = dict(outcome="signal", error_type=sig, message=f"child killed by {sig}",
                       traceback=_signal_where(req["workdir"]))
        else:
            res = dict(outcome="signal", error_type=f"exit {os.WEXITSTATUS(status)}",
                       message="child ended without a result", traceback=_signal_where(req["workdir"]))
        res["where"] = _fault_where(res["traceback"])
    res.setdefault("seconds", time.monotonic() - t0)
    return res


def _fault_where(text: str) -> str:
    """Innermost apekit frame of a faulthandler dump (its first ``File`` line is innermost)."""
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("File ") and f"{os.sep}apekit{os.sep}" in line and "fuzz" not in line:
            try:
                fname = line.split('"')[1]
                rest = line.split('"')[2]
                lineno = rest.split("line")[1].split()[0]
                func = rest.split(" in ")[-1]
                return f"{os.path.relpath(fname, os.path.dirname(_APEKIT_DIR))}:{func}:{lineno}"
            except IndexError:
                return ""
    return ""


def _zygote() -> None:  # pragma: no cover - runs in the zygote process
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import numpy  # noqa: F401
    import pyarrow  # noqa: F401
    import pyarrow.parquet  # noqa: F401
    import torch

    torch.set_num_threads(1)
    import apekit.cli  # noqa: F401
    import apekit.data.cache_build  # noqa: F401
    import apekit.data.dataset  # noqa: F401
    from apekit.data.sources import _load_builtins

    _load_builtins()
    out = sys.stdout
    out.write("ready\n")
    out.flush()
    for line in sys.stdin:
        if not line.strip():
            continue
        res = run_forked(json.loads(line))
        out.write(json.dumps(res) + "\n")
        out.flush()


class Runner:
    """A zygote process that runs cases in forked children (see the module docstring).

    Args:
        timeout_s: wall-clock limit per case.
        memory_bytes: address space each child may add to what it was forked with (its
            ``RLIMIT_AS`` is that plus this).
        cli: also check ``apekit data inspect --deep`` on every case.
    """

    def __init__(self, timeout_s: float = 10.0, memory_bytes: int = 2 << 30, cli: bool = False) -> None:
        self.timeout_s = timeout_s
        self.memory_bytes = memory_bytes
        self.cli = cli
        self._proc: Optional[subprocess.Popen] = None

    def _start(self) -> subprocess.Popen:
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
                   PYTHONFAULTHANDLER="1")
        repo = os.path.dirname(_APEKIT_DIR)
        env["PYTHONPATH"] = repo + os.pathsep + env.get("PYTHONPATH", "")
        proc = subprocess.Popen([sys.executable, "-c", "from apekit.testing.fuzz.runner import _zygote; _zygote()"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, env=env, text=True, bufsize=1, cwd=repo)
        ready = proc.stdout.readline()
        if ready.strip() != "ready":
            raise RuntimeError(f"fuzz zygote failed to start: {ready!r}")
        return proc

    def run(self, path: str, workdir: str) -> Result:
        """Run the pipeline on ``path``; ``workdir`` is a scratch directory for this case."""
        if self._proc is None or self._proc.poll() is not None:
            self._proc = self._start()
        cache = os.path.join(workdir, "cache")
        req = dict(path=path, workdir=workdir, cache_dir=cache, timeout_s=self.timeout_s,
                   memory_bytes=self.memory_bytes, cli=self.cli)
        self._proc.stdin.write(json.dumps(req) + "\n")
        self._proc.stdin.flush()
        line = self._proc.stdout.readline()
        if not line:
            self._proc = None
            return Result("signal", error_type="zygote", message="the fuzz zygote died")
        return Result.from_dict(json.loads(line))

    def close(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.stdin.close()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
        self._proc = None

    def __enter__(self) -> "Runner":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def result_dict(res: Result) -> Dict[str, Any]:
    return asdict(res)


if __name__ == "__main__":  # pragma: no cover
    _zygote()
