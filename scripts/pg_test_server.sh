#!/usr/bin/env bash
# A throwaway PostgreSQL cluster for the tests, on 127.0.0.1 only (Debian's postgresql package).
#   scripts/pg_test_server.sh start [DIR] [PORT]   -> prints the URL of database blendbench_test
#   scripts/pg_test_server.sh stop  [DIR]
# The server refuses to run as root, so as root it runs as the `postgres` user the package creates.
set -euo pipefail
cmd=${1:?usage: pg_test_server.sh start|stop [DIR] [PORT]}
dir=${2:-/tmp/blendbench-pg}
port=${3:-54329}
bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1 || true)
if [ -z "$bin" ] || [ ! -x "$bin/initdb" ]; then
    echo "pg_test_server: no PostgreSQL server binaries (apt-get install postgresql)" >&2
    exit 3
fi
as_pg() {
    if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}
case "$cmd" in
start)
    mkdir -p "$dir"
    [ "$(id -u)" = 0 ] && chown postgres: "$dir"
    if [ ! -f "$dir/data/PG_VERSION" ]; then
        as_pg "$bin/initdb" -D "$dir/data" -U postgres -A trust --no-sync -E UTF8 >"$dir/initdb.log" 2>&1 \
            || { cat "$dir/initdb.log" >&2; exit 1; }
    fi
    if ! as_pg "$bin/pg_ctl" -D "$dir/data" status >/dev/null 2>&1; then
        # loopback TCP and a socket in DIR; fsync off: a test database, rebuilt each run
        as_pg "$bin/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 60 start \
            -o "-c listen_addresses=127.0.0.1 -p $port -k $dir -c fsync=off -c max_connections=60" >/dev/null \
            || { tail -20 "$dir/server.log" >&2; exit 1; }
    fi
    as_pg "$bin/psql" -h 127.0.0.1 -p "$port" -U postgres -d postgres -tAc \
        "SELECT 1 FROM pg_database WHERE datname='blendbench_test'" | grep -q 1 \
        || as_pg "$bin/createdb" -h 127.0.0.1 -p "$port" -U postgres blendbench_test
    echo "postgresql://postgres@127.0.0.1:$port/blendbench_test"
    ;;
stop)
    [ -f "$dir/data/PG_VERSION" ] && as_pg "$bin/pg_ctl" -D "$dir/data" -m fast -w stop >/dev/null 2>&1 || true
    ;;
*)
    echo "usage: pg_test_server.sh start|stop [DIR] [PORT]" >&2
    exit 2
    ;;
esac
