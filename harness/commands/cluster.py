"""``blendbench cluster``: run a bench cluster's head or a device host (Ray nodes), or show the cluster."""
from __future__ import annotations

import argparse
import subprocess

from harness.cluster.nodes import DEFAULT_CLIENT_PORT, DEFAULT_OBJECT_STORE_MB, DEFAULT_PORT


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "cluster",
        help="Run a bench cluster head or a device host (Ray), or list the cluster's devices.",
        description="A bench cluster is a Ray cluster: one head (schedules, never times) and one device host per "
                    "device, each a Ray worker node carrying the custom resource device:<profile> = 1, so that "
                    "`blendbench nightly --cluster ADDRESS` puts each bench job on the host owning its device "
                    "and never two at once on one device. `head` and `join` run their node in the foreground "
                    "until Ctrl-C. Every host needs the cluster token (docs/team.md).",
    )
    sub = p.add_subparsers(dest="action", required=True)
    h = sub.add_parser("head", help="run the head node here")
    h.add_argument("--host", default="127.0.0.1", help="address the head listens on and advertises "
                                                       "(default: 127.0.0.1, this machine only)")
    h.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"cluster port (default: {DEFAULT_PORT})")
    h.add_argument("--client-port", type=int, default=DEFAULT_CLIENT_PORT,
                   help=f"Ray Client port that `--cluster ray://HOST:PORT` drivers use (default: {DEFAULT_CLIENT_PORT})")
    h.add_argument("--temp-dir", help="Ray's session folder (default: Ray's)")
    j = sub.add_parser("join", help="run a device host here, labelled with its device profile")
    j.add_argument("head", metavar="HEAD:PORT", help="the head's cluster address")
    j.add_argument("--device", required=True, help="device profile in harness/timing/devices.toml this host owns")
    j.add_argument("--host", help="this host's address in the cluster (default: Ray's choice)")
    j.add_argument("--cpus", type=int, default=1, help="CPUs Ray may schedule here besides the device (default: 1)")
    for q in (h, j):
        q.add_argument("--object-store-mb", type=int, default=DEFAULT_OBJECT_STORE_MB,
                       help=f"Ray object store size (default: {DEFAULT_OBJECT_STORE_MB} MB)")
        q.add_argument("--token", help="cluster auth token file (default: $RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token)")
    s = sub.add_parser("status", help="list the devices of a running cluster and their hosts")
    s.add_argument("address", help="ray://HEAD:CLIENT_PORT, HEAD:PORT or auto")


def run(args: argparse.Namespace) -> int:
    from harness.cluster import nodes

    if args.action == "status":
        from harness.cluster.jobs import cluster_devices, connect, disconnect

        nodes.token_env()
        connect(args.address)
        try:
            devs = cluster_devices()
        finally:
            disconnect()
        for d, hosts in sorted(devs.items()):
            print(f"{d}: " + ", ".join(f"{n['host']} ({n['address']}, node {n['node_id'][:12]})" for n in hosts))
        if not devs:
            print("no device host in the cluster")
        return 0
    env = nodes.base_env(args.token)
    if args.action == "head":
        argv = nodes.head_argv(args.host, args.port, args.client_port, args.object_store_mb, args.temp_dir)
    else:
        argv = nodes.join_argv(args.head, args.device, args.host, args.cpus, args.object_store_mb)
    try:
        return subprocess.call(argv, env=env)
    except KeyboardInterrupt:
        return 0
