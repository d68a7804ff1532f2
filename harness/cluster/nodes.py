"""Bring up the Ray nodes of a bench cluster: the head and the device hosts.

``blendbench cluster head`` / ``blendbench cluster join HEAD:PORT --device NAME``
build a ``ray start --block`` command (so the node lives as long as the command, and
Ctrl-C or killing its process group takes the node down) with the settings a bench
cluster needs: no CPUs on the head (it schedules, it never times), the device's
custom resource ``device:<NAME>`` = 1 on its host, a small object store, no
dashboard, no usage stats, and quick detection of a dead host. Every node and driver
needs the cluster's auth token (``ray get-auth-token --generate`` once, then the
same ``~/.ray/auth_token`` or ``$RAY_AUTH_TOKEN_PATH`` on every host).

Run as ``python -m harness.cluster.nodes <ray start args>``, this module is the ray
CLI with one change: Ray rewrites a loopback ``--node-ip-address`` to the machine's
outward address, which a one-machine test cluster must not use; here a node asked to
live on 127.0.0.1 stays there (a head also runs its helper processes in Ray's
one-machine address mode).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from models.errors import BadInput

DEFAULT_PORT = 6379
DEFAULT_CLIENT_PORT = 10001
DEFAULT_OBJECT_STORE_MB = 100     # artifacts are a few MB; Ray's minimum is ~75 MB
# a host that stops answering is declared dead after about period x threshold
HEALTH_ENV = {"RAY_health_check_period_ms": "1000", "RAY_health_check_timeout_ms": "1000",
              "RAY_health_check_failure_threshold": "5"}
# the head's Ray Client proxy waits this long for a driver's own server process to answer (Ray's default, 30 s,
# is short for a 2-core head that is also importing torch for a nightly); a start that hangs costs this much
# before the driver asks again (harness.cluster.jobs.CONNECT_ATTEMPTS), so not more
CLIENT_SERVER_TIMEOUT_ENV = {"RAY_CLIENT_SERVER_CHECK_CHANNEL_TIMEOUT_S": "45"}


def token_env(token: str | None = None) -> dict:
    """The environment that points Ray at the cluster's auth token; BadInput when there is none."""
    path = Path(token or os.environ.get("RAY_AUTH_TOKEN_PATH") or Path.home() / ".ray" / "auth_token")
    if not os.environ.get("RAY_AUTH_TOKEN") and not path.is_file():
        raise BadInput(f"{path}: no Ray cluster token; make one on the head with `ray get-auth-token --generate` "
                       "and copy ~/.ray/auth_token to every host (or pass --token FILE)")
    return {"RAY_AUTH_TOKEN_PATH": str(path)} if path.is_file() else {}


def base_env(token: str | None = None) -> dict:
    return {**os.environ, **token_env(token), "RAY_USAGE_STATS_ENABLED": "0", **HEALTH_ENV}


def head_argv(host: str = "127.0.0.1", port: int = DEFAULT_PORT, client_port: int = DEFAULT_CLIENT_PORT,
              object_store_mb: int = DEFAULT_OBJECT_STORE_MB, temp_dir: str | None = None) -> list[str]:
    argv = [sys.executable, "-m", "harness.cluster.nodes", "start", "--head", "--block", f"--node-ip-address={host}",
            f"--port={port}", f"--ray-client-server-port={client_port}", "--num-cpus=0", "--num-gpus=0",
            f"--object-store-memory={object_store_mb * 2**20}", "--include-dashboard=false", "--disable-usage-stats"]
    return argv + ([f"--temp-dir={temp_dir}"] if temp_dir else [])


def join_argv(head: str, device: str, host: str | None = None, cpus: int = 1,
              object_store_mb: int = DEFAULT_OBJECT_STORE_MB) -> list[str]:
    from harness.timing.budget import device_profile

    device_profile(device)            # a device host is labelled with a known profile
    argv = [sys.executable, "-m", "harness.cluster.nodes", "start", "--block", f"--address={head}",
            f"--num-cpus={cpus}", "--num-gpus=0", f"--resources={{\"device:{device}\": 1}}",
            f"--object-store-memory={object_store_mb * 2**20}",
            "--disable-usage-stats"]
    return argv + ([f"--node-ip-address={host}"] if host else [])


def _main() -> None:
    loopback = any(a in ("--node-ip-address=127.0.0.1", "--node-ip-address=localhost") for a in sys.argv)
    if loopback and "--head" in sys.argv:
        # every process of a loopback head (GCS, Ray Client servers) resolves addresses as a one-machine
        # Ray does; read by ray at import, inherited by the processes the head starts
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    if "--head" in sys.argv:
        for k, v in CLIENT_SERVER_TIMEOUT_ENV.items():
            os.environ.setdefault(k, v)
    import ray._private.services as services

    if loopback:
        services.resolve_ip_for_localhost = lambda h: "127.0.0.1"   # keep a loopback node on loopback
    from ray.scripts.scripts import main

    sys.argv = ["ray", *sys.argv[1:]]
    main()


if __name__ == "__main__":
    _main()
