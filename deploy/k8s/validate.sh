#!/usr/bin/env bash
# Renders the kustomize base and both overlays, validates every manifest strictly against the
# Kubernetes 1.29, 1.30 and 1.31 schemas (kubernetes-validate, schemas bundled, offline), and
# runs checkov, failing on any finding that checkov-baseline.txt does not accept.
#   bash deploy/k8s/validate.sh [VENV]     VENV holds kubernetes-validate and checkov
set -euo pipefail
cd "$(dirname "$0")"
venv=${1:-${BOXPUSH_TEST_TOOLS:-../../target/test-tools}/venv}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
render() {
  if command -v kubectl >/dev/null; then kubectl kustomize "$1"; else "$venv/bin/kustomize" build "$1"; fi
}
# The accepted findings; a security-context check may never be among them.
skip=$(grep -v '^#' checkov-baseline.txt | awk 'NF {print $1}' | paste -sd, -)
for forbidden in CKV_K8S_20 CKV_K8S_22 CKV_K8S_23 CKV_K8S_25 CKV_K8S_28 CKV_K8S_29 CKV_K8S_30 \
                 CKV_K8S_31 CKV_K8S_37 CKV_K8S_38 CKV_K8S_40; do
  if [[ ",$skip," == *",$forbidden,"* ]]; then
    echo "checkov-baseline.txt accepts the security-context finding $forbidden" >&2
    exit 1
  fi
done
for overlay in base overlays/plain overlays/tls; do
  name=${overlay//\//-}
  render "$overlay" > "$out/$name.yaml"
  for k in 1.29 1.30 1.31; do
    "$venv/bin/kubernetes-validate" --strict --quiet -k "$k" "$out/$name.yaml"
  done
  echo "$overlay: rendered, valid for Kubernetes 1.29, 1.30 and 1.31"
  report=$("$venv/bin/checkov" -f "$out/$name.yaml" --framework kubernetes --compact --quiet \
    --skip-check "$skip" 2>/dev/null) || { echo "$report"; echo "checkov: findings in $overlay" >&2; exit 1; }
  echo "$overlay: $(echo "$report" | grep -E 'Passed checks' || echo 'checkov passed')"
done
