#!/usr/bin/env bash
# ros2_run.sh PACKAGE EXECUTABLE [args...]
# Runs a node the way `ros2 run` does: with the ros2 CLI where it exists, otherwise by
# resolving <prefix>/lib/<package>/<executable> through the ament index.
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 PACKAGE EXECUTABLE [args...]" >&2
  exit 2
fi
if [ -z "${WAYVLA_ROOT:-}" ]; then
  . "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/env.sh"
fi
pkg="$1" exe="$2"
shift 2
if command -v ros2 >/dev/null 2>&1; then
  exec ros2 run "$pkg" "$exe" "$@"
fi
prefix=$(python -c 'import sys
from ament_index_python.packages import get_package_prefix, PackageNotFoundError
try:
    print(get_package_prefix(sys.argv[1]))
except PackageNotFoundError:
    sys.exit(1)' "$pkg") || { echo "ros2_run.sh: package '$pkg' not found in the ament index (AMENT_PREFIX_PATH); run 'make setup'" >&2; exit 1; }
path="$prefix/lib/$pkg/$exe"
if [ ! -x "$path" ]; then
  echo "ros2_run.sh: no executable '$exe' in package '$pkg' (looked for $path)" >&2
  exit 1
fi
exec "$path" "$@"
