#!/usr/bin/env bash
# A real Kubernetes control plane for the tests (tests/k8s; `make test` runs this first): kube-apiserver, kube-scheduler and kube-controller-manager built
# from Debian bookworm's `kubernetes` source package (1.20.2), beside Debian's etcd-server. The binaries are
# cached in $ARCOORD_KUBE_BIN (default ~/.cache/arcoord/kube-<version>); a second run only checks them.
#
# Two fixes make the 1.20 source work with bookworm's Go 1.19: its vendored modern-go/reflect2 1.0.1 crashes the
# API server at run time under Go 1.18 and later (`fatal error: fault` in map iteration on the first writes), so
# it is swapped for Debian's golang-github-modern-go-reflect2-dev (1.0.2); and nothing is fetched (GOPROXY=off).
set -euo pipefail

version="1.20.5+really1.20.2-1.1+deb12u1"
bin="${ARCOORD_KUBE_BIN:-$HOME/.cache/arcoord/kube-1.20.2}"
targets=(kube-apiserver kube-scheduler kube-controller-manager)

have_all() {
  for t in "${targets[@]}"; do [ -x "$bin/$t" ] || return 1; done
  command -v etcd >/dev/null
}
if have_all; then
  echo "kubernetes control plane: cached in $bin"
  exit 0
fi

need=()
for pkg in golang-go etcd-server golang-github-modern-go-reflect2-dev dpkg-dev debian-archive-keyring rsync; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo=sudo
  echo "kubernetes control plane: installing ${need[*]}"
  $sudo env DEBIAN_FRONTEND=noninteractive apt-get update -qq
  $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}"
fi

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# A private deb-src list: the machine's own apt configuration stays as it is.
mkdir -p "$work/apt/lists/partial" "$work/apt/cache/archives/partial"
cat >"$work/apt/src.sources" <<EOF
Types: deb-src
URIs: http://deb.debian.org/debian
Suites: bookworm
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
apt_opts=(-o Dir::Etc::SourceList=/dev/null -o "Dir::Etc::SourceParts=$work/apt" -o APT::Sandbox::User=root
  -o "Dir::State::Lists=$work/apt/lists" -o "Dir::Cache=$work/apt/cache")
apt-get -qq "${apt_opts[@]}" update
(cd "$work" && apt-get -qq "${apt_opts[@]}" source --download-only "kubernetes=$version" 2>/dev/null)
dpkg-source -x --no-check "$work"/kubernetes_*.dsc "$work/src" >/dev/null

reflect2="$work/src/vendor/github.com/modern-go/reflect2"
rm -rf "$reflect2"
cp -r /usr/share/gocode/src/github.com/modern-go/reflect2 "$reflect2"

echo "kubernetes control plane: building ${targets[*]} (about 6 minutes on 2 cores) ..."
what=$(printf 'cmd/%s ' "${targets[@]}")
(cd "$work/src" && GOPROXY=off GOFLAGS=-mod=vendor CGO_ENABLED=0 GOCACHE="$work/gocache" \
  make WHAT="${what% }" >"$work/build.log" 2>&1) || { tail -40 "$work/build.log" >&2; exit 1; }
mkdir -p "$bin"
for t in "${targets[@]}"; do
  install -m 0755 "$work/src/_output/bin/$t" "$bin/$t"
done
"$bin/kube-apiserver" --version
echo "kubernetes control plane: built into $bin"
