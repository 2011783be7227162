#!/usr/bin/env bash
# Make sure the image the Dockerfile builds FROM exists: pull it, or, where no container registry
# can be reached (the CI machines), build a local stand-in and tag it with that name.
#
#   docker/make-standin-base.sh [TAG]      (default python:3.12-slim)
#
# The stand-in is a minimal Debian bookworm (debootstrap, about a minute) with python3,
# python3-venv and ca-certificates, plus this machine's extra CA certificates, so that pip inside
# the image trusts what pip on the host trusts. It has Python 3.11, not 3.12: the project
# supports both, and the Dockerfile installs into a venv either way. Nothing is done if TAG exists.
set -euo pipefail
tag=${1:-python:3.12-slim}
if docker image inspect "$tag" >/dev/null 2>&1; then
    echo "make-standin-base: $tag exists"
    exit 0
fi
if timeout 60 docker pull "$tag" >/dev/null 2>&1; then
    echo "make-standin-base: pulled $tag"
    exit 0
fi
command -v debootstrap >/dev/null || {
    echo "make-standin-base: cannot pull $tag and debootstrap is not installed" \
        "(apt-get install -y debootstrap)" >&2
    exit 1
}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
root=$(mktemp -d /var/tmp/standin-rootfs.XXXXXX)
trap 'rm -rf "$root"' EXIT
echo "make-standin-base: cannot pull $tag: building a stand-in from Debian bookworm ($mirror)"
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
    bookworm "$root" "$mirror" >"$root.log" 2>&1 || {
    tail -n 20 "$root.log" >&2
    exit 1
}
rm -f "$root.log"
if compgen -G "/usr/local/share/ca-certificates/*" >/dev/null; then
    cp -r /usr/local/share/ca-certificates/. "$root/usr/local/share/ca-certificates/"
fi
chroot "$root" update-ca-certificates >/dev/null
chroot "$root" apt-get clean
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin
tar -C "$root" -c . | docker import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'CMD ["python3"]' \
    - "$tag" >/dev/null
echo "make-standin-base: tagged the stand-in as $tag"
