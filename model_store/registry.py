"""A registry of bundles over one directory, with the shipped ones as fallback (torch-free).

Layout of the user's registry (``root``)::

    <root>/<version>/        one published bundle per version (immutable)
    <root>/active            text file naming the active version (replaced atomically)
    <root>/.publish-*        temporary directories of publishes in progress (never listed)

The shipped reference bundles (:data:`SHIPPED_ROOT`, read-only package data with its own
``active`` alias) are the fallback: a version is looked up in ``root`` first, then there;
while ``root`` holds no bundle and no alias, the shipped alias is the active version, so a
fresh install serves out of the box.  Publishing and activating always write to ``root``
(activation may name a shipped bundle); the shipped directory is never written.

Publishing copies a verified bundle into a hidden temporary directory of the root, fsyncs
it and renames it into place, so a reader sees either no bundle or a complete one.  The
default root comes from the settings (:mod:`koopline.model_store.settings`), never from
here.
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

__all__ = ["ACTIVE_FILE", "SHIPPED_ROOT", "BundleSummary", "Registry"]

log = logging.getLogger(__name__)

ACTIVE_FILE = "active"
#: the reference bundles shipped in the package (read-only)
SHIPPED_ROOT = Path(__file__).resolve().parent / "bundles"
_TMP_PREFIX = ".publish-"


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
    path: Path | None = None
    shipped: bool = False  #: one of the shipped reference bundles (read-only)


class Registry:
    """Bundles under `root`, then under `shipped` (see the module doc); ``shipped=None``:
    no fallback."""

    def __init__(self, root: str | Path, *, shipped: str | Path | None = None) -> None:
        self.root = Path(root)
        self.shipped = Path(shipped) if shipped is not None else None
        if self.shipped is not None and _same_dir(self.root, self.shipped):
            self.shipped = None  # the shipped directory itself (regenerating it)

    def __repr__(self) -> str:
        return f"Registry({str(self.root)!r}, shipped={self.shipped and str(self.shipped)!r})"

    # --- reading -------------------------------------------------------------------
    def _using_shipped_alias(self) -> bool:
        return self.shipped is not None and not (self.root / ACTIVE_FILE).exists() \
            and not _published(self.root)

    def versions(self) -> list[str]:
        """Published versions (the user's and the shipped ones), sorted by name (temporary
        directories are never included)."""
        shipped = _published(self.shipped) if self.shipped is not None else []
        return sorted(set(_published(self.root)) | set(shipped))

    def _locate(self, version: str) -> Path | None:
        for root in (self.root, self.shipped):
            if root is not None and (root / version / "manifest.json").is_file():
                return root / version
        return None

    def is_shipped(self, version: str) -> bool:
        """Whether `version` resolves to a shipped bundle (not shadowed by the user's)."""
        p = self._locate(version)
        return p is not None and self.shipped is not None and p.parent == self.shipped

    def list(self) -> list[BundleSummary]:
        """A summary per published bundle (structure checked, file hashes not: see verify)."""
        active = self.active_version()
        out = []
        for v in self.versions():
            path = self._locate(v)
            where = dict(path=path, shipped=self.is_shipped(v))
            try:
                m = Bundle.open(path, verify=False).manifest
                out.append(BundleSummary(v, m.kind, m.created, m.schema.line, v == active,
                                         m.metrics, **where))
            except BundleError as e:
                out.append(BundleSummary(v, None, None, None, v == active, {}, str(e), **where))
        return out

    def path_of(self, version: str) -> Path:
        """Directory of a published version; BundleError naming the known ones if unknown."""
        _check_version(version)
        p = self._locate(version)
        if p is None:
            known = self.versions()
            where = f"{self.root}" + (f" or {self.shipped}" if self.shipped else "")
            raise BundleError(f"no bundle {version!r} in {where}; published: {known or 'none'}")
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
        """The user's alias; while the user's registry is empty, the shipped one."""
        f = (self.shipped if self._using_shipped_alias() else self.root) / ACTIVE_FILE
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
        if dest.exists() or self._locate(version) is not None:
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
        """Make `version` (the user's or a shipped one) the active bundle: verified first,
        the user's alias is replaced atomically."""
        self.verify(version)
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f".{ACTIVE_FILE}-{uuid.uuid4().hex[:8]}"
        with open(tmp, "w") as f:
            f.write(version + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.root / ACTIVE_FILE)
        fsync_dir(self.root)
        log.info("active bundle in %s is now %s", self.root, version)

    def _same_or_refuse(self, version: str, src: Bundle) -> str:
        existing = Bundle.open(self.path_of(version), verify=True)
        if existing.content_hash != src.content_hash:
            raise BundleError(
                f"version {version!r} is already published with different content; bundles are "
                "immutable: publish under a new version"
            )
        return version


def _published(root: Path) -> list[str]:
    """The versions published under one directory (temporary ones never)."""
    if not root.is_dir():
        return []
    return sorted(
        p.name for p in root.iterdir()
        if p.is_dir() and not p.name.startswith(".") and (p / "manifest.json").is_file()
    )


def _same_dir(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


def _check_version(version: str) -> None:
    if version == ACTIVE_FILE or not re.fullmatch(VERSION_PATTERN, version):
        raise BundleError(
            f"{version!r} is not a valid bundle version (letters, digits, '.', '_', '+', '-'; "
            f"not {ACTIVE_FILE!r})"
        )

