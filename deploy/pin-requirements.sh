#!/usr/bin/env bash
# Re-pin deploy/requirements-service.txt (what the irvs-service image installs) to the versions installed in .venv.
# Run it after changing the service extra in pyproject.toml; tests/deploy fails while the two disagree.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
.venv/bin/python -m pip freeze --exclude-editable >"$tmp/freeze.txt"
.venv/bin/python -m pip install --dry-run --ignore-installed --quiet --report "$tmp/report.json" \
  -c "$tmp/freeze.txt" ".[service]"
.venv/bin/python - "$tmp/report.json" >deploy/requirements-service.txt <<'PY'
import json
import sys

report = json.load(open(sys.argv[1]))
pins = sorted(
    (item["metadata"]["name"].lower().replace("_", "-"), item["metadata"]["version"])
    for item in report["install"]
    if item["metadata"]["name"] != "irvs"
)
print("# Every package the irvs-service image installs: the service extra of pyproject.toml and what it pulls in,")
print("# pinned to the versions the test suite runs with. Written by deploy/pin-requirements.sh; do not edit by hand.")
for name, version in pins:
    print(f"{name}=={version}")
PY
echo "wrote deploy/requirements-service.txt"
