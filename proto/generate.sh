#!/usr/bin/env bash
# Regenerate the Python code of the wire contract (proto/gearwatch/v1/*.proto).
#
#   proto/generate.sh          write *_pb2.py, *_pb2.pyi and *_pb2_grpc.py beside the protos
#   proto/generate.sh --check  regenerate into a temporary directory and diff with the
#                              committed files; exit 1 on any drift (CI runs this)
#
# The generator is pinned: another grpcio-tools version writes different code (and a
# different minimum runtime check), which would show up as drift.
set -euo pipefail

readonly GRPCIO_TOOLS_VERSION="1.85.4"
cd "$(dirname "$0")"

mode="write"
case "${1:-}" in
    "") ;;
    --check) mode="check" ;;
    *) echo "usage: $0 [--check]" >&2; exit 2 ;;
esac

python="${PYTHON:-python3}"
installed="$("$python" -c 'import importlib.metadata as m; print(m.version("grpcio-tools"))' 2>/dev/null || true)"
if [[ "$installed" != "$GRPCIO_TOOLS_VERSION" ]]; then
    echo "$0: need grpcio-tools==$GRPCIO_TOOLS_VERSION, found '${installed:-none}'" >&2
    echo "    pip install grpcio-tools==$GRPCIO_TOOLS_VERSION" >&2
    exit 2
fi

out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT

# -I . makes the import path of each proto its path under proto/ (gearwatch/v1/...),
# so generated imports read `from gearwatch.v1 import ingest_pb2`.
mapfile -t protos < <(find gearwatch -name '*.proto' | LC_ALL=C sort)
"$python" -m grpc_tools.protoc -I . \
    --python_out="$out" --pyi_out="$out" --grpc_python_out="$out" "${protos[@]}"

generated=()
while IFS= read -r -d '' file; do
    generated+=("${file#"$out"/}")
done < <(find "$out" -type f \( -name '*_pb2.py' -o -name '*_pb2.pyi' -o -name '*_pb2_grpc.py' \) -print0)

if [[ "$mode" == "write" ]]; then
    for rel in "${generated[@]}"; do
        cp "$out/$rel" "$rel"
    done
    echo "generated ${#generated[@]} files with grpcio-tools $GRPCIO_TOOLS_VERSION"
    exit 0
fi

drift=0
for rel in "${generated[@]}"; do
    if ! diff -u "$rel" "$out/$rel"; then
        drift=1
    fi
done
# A committed generated file whose proto is gone is drift too.
while IFS= read -r -d '' file; do
    if [[ ! -e "$out/$file" ]]; then
        echo "$0: $file has no proto any more" >&2
        drift=1
    fi
done < <(find gearwatch -type f \( -name '*_pb2.py' -o -name '*_pb2.pyi' -o -name '*_pb2_grpc.py' \) -print0)
if [[ "$drift" -ne 0 ]]; then
    echo "$0: generated code is out of date: run proto/generate.sh and commit the result" >&2
    exit 1
fi
echo "generated code is up to date (grpcio-tools $GRPCIO_TOOLS_VERSION)"
