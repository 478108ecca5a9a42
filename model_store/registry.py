"""A registry of bundles over one directory (torch-free).

Layout::

    <root>/<version>/        one published bundle per version (immutable)
    <root>/active            text file naming the active version (replaced atomically)
    <root>/.publish-*        temporary directories of publishes in progress (never listed)

The default root is ``$KOOPLINE_MODEL_STORE`` if set, else ``model_store/bundles`` inside
the project (where the shipped reference bundles live).  Publishing copies a verified
bundle into a hidden temporary directory of the root, fsyncs it and renames it into place,
so a reader sees either no bundle or a complete one.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

from koopline.model_store.bundle import VERSION_PATTERN, Bundle, BundleError, fsync_dir, fsync_tree

__all__ = ["ACTIVE_FILE", "BundleSummary", "Registry", "default_root"]

log = logging.getLogger(__name__)

ACTIVE_FILE = "active"
ENV_ROOT = "KOOPLINE_MODEL_STORE"
_TMP_PREFIX = ".publish-"


def default_root() -> Path:
    """``$KOOPLINE_MODEL_STORE``, else ``<project>/model_store/bundles``."""
    env = os.environ.get(ENV_ROOT)
    return Path(env) if env else Path(__file__).resolve().parent / "bundles"


@dataclass(frozen=True)
class BundleSummary:
    """One line of :meth:`Registry.list`.  `problem` says why a bundle cannot be opened."""

    version: str
    kind: str | None
    created: str | None
    line: str | None
    active: bool
    metrics: dict
    problem: str | None = None


class Registry:
    """Bundles under `root` (see the module doc for the layout)."""

    def __init__(self, root: str | Path | None = None) -> None:
        self.root = Path(root) if root is not None else default_root()

    def __repr__(self) -> str:
        return f"Registry({str(self.root)!r})"

    # --- reading -------------------------------------------------------------------
    def versions(self) -> list[str]:
        """Published versions, sorted by name (temporary directories are never included)."""
        if not self.root.is_dir():
            return []
        return sorted(
            p.name for p in self.root.iterdir()
            if p.is_dir() and not p.name.startswith(".") and (p / "manifest.json").is_file()
        )

    def list(self) -> list[BundleSummary]:
        """A summary per published bundle (structure checked, file hashes not: see verify)."""
        active = self.active_version()
        out = []
        for v in self.versions():
            try:
                m = Bundle.open(self.root / v, verify=False).manifest
                out.append(BundleSummary(v, m.kind, m.created, m.schema.line, v == active, m.metrics))
            except BundleError as e:
                out.append(BundleSummary(v, None, None, None, v == active, {}, str(e)))
        return out

    def path_of(self, version: str) -> Path:
        """Directory of a published version; BundleError naming the known ones if unknown."""
        _check_version(version)
        p = self.root / version
        if not (p / "manifest.json").is_file():
            known = self.versions()
            raise BundleError(
                f"no bundle {version!r} in {self.root}; published: {known or 'none'}"
            )
        return p

    def open(self, version: str, verify: bool = True) -> Bundle:
        return Bundle.open(self.path_of(version), verify=verify)

    def verify(self, version: str) -> Bundle:
        """Open with every check (hashes included); raises BundleError on any problem."""
        b = self.open(version, verify=True)
        if b.version != version:
            raise BundleError(
                f"directory {version!r} holds a bundle whose manifest says version {b.version!r}"
            )
        return b

    def active_version(self) -> str | None:
        f = self.root / ACTIVE_FILE
        if not f.is_file():
            return None
        v = f.read_text().strip()
        return v or None

    def open_active(self, verify: bool = True) -> Bundle:
        v = self.active_version()
        if v is None:
            raise BundleError(
                f"no active bundle in {self.root}: publish one and run `koopline model activate VERSION`"
            )
        return self.open(v, verify=verify)

    # --- writing -------------------------------------------------------------------
    def publish(self, bundle: str | Path | Bundle) -> str:
        """Verify a staged bundle (directory or opened Bundle), copy it in atomically.

        Returns its version.  Publishing the same content under an existing version again
        is a no-op; different content under an existing version is refused (immutable).
        """
        src = bundle if isinstance(bundle, Bundle) else Bundle.open(bundle, verify=True)
        Bundle.open(src.path, verify=True)  # an opened Bundle may have changed on disk since
        version = src.version
        _check_version(version)
        dest = self.root / version
        if dest.exists():
            return self._same_or_refuse(version, src)
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f"{_TMP_PREFIX}{version}-{uuid.uuid4().hex[:8]}"
        try:
            shutil.copytree(src.path, tmp, ignore=shutil.ignore_patterns("cache"))
            Bundle.open(tmp, verify=True)  # what lands is exactly what was verified
            fsync_tree(tmp)
            try:
                os.rename(tmp, dest)
            except OSError:
                if dest.exists():  # a concurrent publish of the same version won the race
                    return self._same_or_refuse(version, src)
                raise
            fsync_dir(self.root)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        log.info("published bundle %s (%s) to %s", version, src.kind, self.root)
        return version

    def activate(self, version: str) -> None:
        """Make `version` the active bundle (verified first; the alias is replaced atomically)."""
        self.verify(version)
        tmp = self.root / f".{ACTIVE_FILE}-{uuid.uuid4().hex[:8]}"
        with open(tmp, "w") as f:
            f.write(version + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.root / ACTIVE_FILE)
        fsync_dir(self.root)
        log.info("active bundle in %s is now %s", self.root, version)

    def _same_or_refuse(self, version: str, src: Bundle) -> str:
        existing = Bundle.open(self.root / version, verify=True)
        if existing.content_hash != src.content_hash:
            raise BundleError(
                f"version {version!r} is already published with different content; bundles are "
                "immutable: publish under a new version"
            )
        return version


def _check_version(version: str) -> None:
    if version == ACTIVE_FILE or not re.fullmatch(VERSION_PATTERN, version):
        raise BundleError(
            f"{version!r} is not a valid bundle version (letters, digits, '.', '_', '+', '-'; "
            f"not {ACTIVE_FILE!r})"
        )

