"""CPU thread count and OpenMP wait policy, chosen once at the CLI / API edge.

torch's CPU kernels run on OpenMP threads. With the default *active* wait policy an
idle thread spins for a while before it sleeps; on a machine whose cores other
processes also use, the spinning threads take cores from the thread holding the work,
and two threads become several times slower than one (docs/benchmarks.md). The
*passive* policy sleeps at once: a little slower on an idle machine, never that slow on
a loaded one.

The wait policy is read by the OpenMP runtime when it is loaded, i.e. when torch is
first imported, so :func:`prepare_environment` must run before that (the ``occplan``
command does it first thing). The thread count can change at any time
(:func:`set_threads`).

Environment (read by :func:`prepare_environment` and :func:`threads_from_env`):

* ``OCCPLAN_THREADS``: torch intra-op threads (a positive int; unset: torch's default,
  one per core). A command's own ``--threads`` flag takes precedence.
* ``OCCPLAN_WAIT_POLICY``: ``passive`` (default) or ``active``; copied into
  ``OMP_WAIT_POLICY`` unless that is set already (an explicit ``OMP_WAIT_POLICY``
  wins).

This module does not import torch at import time.
"""

from __future__ import annotations

import os
import sys

from occplan.errors import ConfigError

ENV_THREADS = "OCCPLAN_THREADS"
ENV_WAIT_POLICY = "OCCPLAN_WAIT_POLICY"
WAIT_POLICIES: tuple[str, ...] = ("passive", "active")
DEFAULT_WAIT_POLICY = "passive"


def threads_from_env(environ: dict[str, str] | None = None) -> int | None:
    """``OCCPLAN_THREADS`` as a positive int, None when unset or empty."""
    env = os.environ if environ is None else environ
    raw = env.get(ENV_THREADS, "").strip()
    if not raw:
        return None
    try:
        value = int(raw)
    except ValueError:
        value = 0
    if value < 1:
        raise ConfigError(f"{ENV_THREADS}={raw!r}: expected a positive integer")
    return value


def wait_policy_from_env(environ: dict[str, str] | None = None) -> str:
    """``OCCPLAN_WAIT_POLICY`` (default passive), validated."""
    env = os.environ if environ is None else environ
    raw = env.get(ENV_WAIT_POLICY, "").strip().lower() or DEFAULT_WAIT_POLICY
    if raw not in WAIT_POLICIES:
        raise ConfigError(f"{ENV_WAIT_POLICY}={raw!r}: expected one of {WAIT_POLICIES}")
    return raw


def prepare_environment(environ: dict[str, str] | None = None) -> str:
    """Set ``OMP_WAIT_POLICY`` from ``OCCPLAN_WAIT_POLICY`` unless it is set already.

    Call before the first ``import torch``; returns the policy the OpenMP runtime will
    use. Once torch is imported the runtime has read its setting: nothing is changed then
    and the policy in effect (``OMP_WAIT_POLICY``, else the runtime's ``active``) is
    returned.
    """
    env = os.environ if environ is None else environ
    threads_from_env(env)  # fail early on a malformed value
    if "torch" not in sys.modules:
        env.setdefault("OMP_WAIT_POLICY", wait_policy_from_env(env).upper())
    return env.get("OMP_WAIT_POLICY", "active").lower()


def set_threads(threads: int | None = None) -> int:
    """Set torch's intra-op threads to ``threads``, else ``OCCPLAN_THREADS``, else leave
    torch's default; returns the count in effect."""
    import torch

    n = threads if threads is not None else threads_from_env()
    if n is not None:
        if not isinstance(n, int) or n < 1:
            raise ConfigError(f"threads: expected a positive integer, got {n!r}")
        torch.set_num_threads(n)
    return torch.get_num_threads()


def thread_settings() -> dict[str, object]:
    """What a benchmark or a results folder should record: threads and wait policy."""
    import torch

    return {"threads": torch.get_num_threads(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "active (runtime default)")}
