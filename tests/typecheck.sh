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
MYPYPATH=.typecheck mypy --explicit-package-bases -p gearwatch.agent -p gearwatch.server -p gearwatch.plugins "$@"
