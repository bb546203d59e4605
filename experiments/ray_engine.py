"""Ray as the parallel engine of sweeps and ``reproduce all``: one start-up path, one auth setting.

A private instance runs on loopback with Ray's **token authentication** on (Ray's own default since
2.5x): :func:`configure_private_instance` puts ``RAY_AUTH_MODE=token`` and a fresh random
``RAY_AUTH_TOKEN`` (one per driver process, never written to disk) into this process's environment
*before Ray is imported*, so the driver and every process it starts (GCS, raylet, workers inherit
the environment) agree. Ray reads its authentication mode when it is imported, so configuring it
after ``import ray`` gives a driver and a cluster that disagree (Ray 2.61's ``AuthenticationError:
Token authentication is enabled on this client, but it has no token``); :func:`start_ray` refuses
that case with :class:`RayStartError` instead of changing the environment under an imported Ray.

A user's own choice is kept: an ``RAY_AUTH_MODE`` already set in the environment (``disabled``
included) and a token already given by ``RAY_AUTH_TOKEN`` / ``RAY_AUTH_TOKEN_PATH``. With
``--address`` the driver joins an existing cluster with the user's configuration, untouched (the
token from ``~/.ray/auth_token`` or the variables above, as Ray documents).

Worker output: a worker's stdout/stderr (Python and C level, so Warp's and Newton's too) goes to a
log file named by the caller (:func:`task_log`), not to the driver's terminal, whose progress
line names the file.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import sys
from collections.abc import Iterator
from pathlib import Path

from sim.errors import DelanError

AUTH_MODE_VAR = "RAY_AUTH_MODE"
TOKEN_VARS = ("RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH")
TOKEN_BYTES = 32  # 256-bit private token, hex-encoded


class RayStartError(DelanError):
    """Ray could not be started or joined (the message names the cause and the fix)."""


def private_instance_env(environ: dict[str, str] | None = None) -> dict[str, str]:
    """The variables a private loopback instance needs beyond ``environ`` (default: this process's):
    ``RAY_AUTH_MODE=token`` unless a mode is already set, and a fresh token unless one is given."""
    env = os.environ if environ is None else environ
    extra: dict[str, str] = {}
    mode = env.get(AUTH_MODE_VAR) or "token"
    if AUTH_MODE_VAR not in env:
        extra[AUTH_MODE_VAR] = mode
    if mode == "token" and not any(env.get(v) for v in TOKEN_VARS):
        extra["RAY_AUTH_TOKEN"] = secrets.token_hex(TOKEN_BYTES)
    return extra


def configure_private_instance() -> None:
    """Put the private instance's authentication settings into ``os.environ`` (before ``import ray``).

    Raises:
        RayStartError: Ray is already imported and the settings are missing (they would not take).
    """
    extra = private_instance_env()
    if not extra:
        return
    if "ray" in sys.modules:
        raise RayStartError(
            "Ray was imported before its private instance was configured (missing "
            f"{', '.join(sorted(extra))}); call experiments.ray_engine.configure_private_instance() "
            "before importing ray, or pass --address of a running cluster"
        )
    os.environ.update(extra)


def start_ray(workers: int, address: str | None = None):
    """Join the cluster at ``address``, or start a private Ray instance on loopback with ``workers``
    CPUs; a no-op if Ray is already initialised in this process. Returns the ``ray`` module.

    Raises:
        RayStartError: ``workers`` < 1, Ray imported before configuration, or Ray failed to start.
    """
    if workers < 1:
        raise RayStartError(f"--workers must be >= 1, got {workers}")
    if not address:
        configure_private_instance()
    import ray

    if ray.is_initialized():
        return ray
    try:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(
                address="local",
                num_cpus=workers,
                include_dashboard=False,
                _node_ip_address="127.0.0.1",
                log_to_driver=False,
            )
    except (ConnectionError, RuntimeError, ray.exceptions.RayError) as exc:
        where = f"the cluster at {address}" if address else "a private instance on loopback"
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RayStartError(f"could not start or join {where}: {type(exc).__name__}: {first}") from exc
    return ray


def task_failure(exc: BaseException) -> str:
    """One line naming a failed Ray task: the worker's own exception where Ray wraps one
    (``RayTaskError.cause``), else Ray's (a worker that died, a lost object)."""
    cause = getattr(exc, "cause", None) or exc
    text = str(cause).strip()
    return f"{type(cause).__name__}: {text.splitlines()[0]}" if text else type(cause).__name__


def shutdown() -> None:
    """Stop this process's Ray connection (and its private instance), if any."""
    if "ray" in sys.modules:
        sys.modules["ray"].shutdown()


@contextlib.contextmanager
def task_log(path: str | Path) -> Iterator[Path]:
    """Send this process's output to ``path`` (appended) for the duration of the block: file
    descriptors 1 and 2 (C and C++ output: Warp, Newton) and ``sys.stdout`` / ``sys.stderr``
    (whatever they are bound to); restores them after. For worker processes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(path, "ab", buffering=0) as raw, open(path, "a", buffering=1) as text:
        try:
            os.dup2(raw.fileno(), 1)
            os.dup2(raw.fileno(), 2)
            with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
                yield path
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
