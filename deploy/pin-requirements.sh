#!/usr/bin/env bash
# Re-pin deploy/requirements-service.txt (what the irvs-service image installs) and deploy/requirements-sim.txt
# (what the irvs-sim image installs) to the versions installed in .venv. Run it after changing the service or
# sim extra in pyproject.toml; tests/deploy fails while the pins and the extras disagree. PYTHON: the environment
# to pin to (default .venv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/.."
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
python="${PYTHON:-.venv/bin/python}"
"$python" -m pip freeze --exclude-editable >"$tmp/freeze.txt"
for extra in service sim; do
  "$python" -m pip install --dry-run --ignore-installed --quiet --report "$tmp/$extra.json" \
    -c "$tmp/freeze.txt" ".[$extra]"
  "$python" - "$tmp/$extra.json" "$extra" >"deploy/requirements-$extra.txt" <<'PY'
import json
import sys

report = json.load(open(sys.argv[1]))
pins = sorted(
    (item["metadata"]["name"].lower().replace("_", "-"), item["metadata"]["version"])
    for item in report["install"]
    if item["metadata"]["name"] != "irvs"
)
extra = sys.argv[2]
print(f"# Every package the irvs-{extra} image installs: the {extra} extra of pyproject.toml and what it pulls in,")
print("# pinned to the versions the test suite runs with. Written by deploy/pin-requirements.sh; do not edit by hand.")
for name, version in pins:
    print(f"{name}=={version}")
PY
  echo "wrote deploy/requirements-$extra.txt"
done
