#!/usr/bin/env bash
# mypy cannot follow setuptools' package-dir mapping (an import hook in an
# editable install), so lay the same mapping out as symlinks and check that.
set -euo pipefail
cd "$(dirname "$0")/.."
tree=.typecheck/gearwatch
rm -rf .typecheck && mkdir -p "$tree"
ln -s ../../agent "$tree/agent"
ln -s ../../server "$tree/server"
ln -s ../../plugins "$tree/plugins"
ln -s ../../proto/gearwatch/v1 "$tree/v1"
# The generated gearwatch.v1 code (grpcio-tools' *_pb2.pyi and untyped *_pb2_grpc.py)
# is not strict-clean and is not ours to edit: use its types, report no errors in it.
# (A per-module setting; if pyproject.toml gains this override, the copy is redundant.)
config=.typecheck/pyproject.toml
cp pyproject.toml "$config"
cat >> "$config" <<'TOML'

[[tool.mypy.overrides]]
module = ["gearwatch.v1.*"]
ignore_errors = true
TOML
MYPYPATH=.typecheck mypy --config-file "$config" --explicit-package-bases -p gearwatch.agent -p gearwatch.server -p gearwatch.plugins "$@"
