"""Where numba keeps dloctl's compiled kernels: a per-user cache directory, never the installed package.

numba's default for ``@njit(cache=True)`` writes ``*.nbi``/``*.nbc`` files into the ``__pycache__``
folder next to each source file. Inside ``site-packages`` that breaks two things: a read-only install
cannot cache, and ``pip uninstall`` leaves those files behind, so a later editable install of the same
venv finds a ``site-packages/dloctl/`` folder without ``__init__.py`` — a namespace package that shadows
the editable one (``ImportError: cannot import name 'RodModel' from 'dloctl.rod' (unknown location)``).

:func:`configure_numba_cache` points ``NUMBA_CACHE_DIR`` at, in order of preference,

1. the user's own ``NUMBA_CACHE_DIR`` if it is set and not empty (left untouched);
2. ``$XDG_CACHE_HOME/dloctl/numba`` (``XDG_CACHE_HOME`` absolute), else ``~/.cache/dloctl/numba``;
3. ``<tempdir>/dloctl-numba-<uid>`` if the directory of 2. cannot be created or written.

It is called by ``dloctl/__init__.py``, i.e. before any dloctl module imports numba (numba reads
``NUMBA_CACHE_DIR`` when it is imported and fixes each function's cache location when the function is
decorated). If numba was imported earlier by someone else, its configuration is reloaded so the
setting still applies to dloctl's kernels. This module imports nothing but ``os`` and ``sys``: it runs on
every ``dloctl`` start, including ``dloctl --help``.

numba keys its cache files by the source file's directory and content hash, so a non-editable and an
editable install of the same version share the directory without mixing entries.
"""

from __future__ import annotations

import os
import sys

__all__ = ["ENV_VAR", "configure_numba_cache", "default_cache_dir"]

ENV_VAR = "NUMBA_CACHE_DIR"


def default_cache_dir() -> str:
    """The per-user directory for dloctl's numba cache (not created here).

    ``$XDG_CACHE_HOME/dloctl/numba`` when ``XDG_CACHE_HOME`` is an absolute path (the XDG base-directory
    rule: relative values are ignored), otherwise ``~/.cache/dloctl/numba``.
    """
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = xdg if os.path.isabs(xdg) else os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "dloctl", "numba")


def _usable(path: str) -> bool:
    """True if ``path`` exists (created if needed) as a directory this process may write into."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return False
    return os.path.isdir(path) and os.access(path, os.W_OK | os.X_OK)


def _temp_cache_dir() -> str:
    import tempfile  # only on the fallback path: keeps the common start cheap

    user = str(os.getuid()) if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
    return os.path.join(tempfile.gettempdir(), f"dloctl-numba-{user}")


def configure_numba_cache() -> str:
    """Set ``NUMBA_CACHE_DIR`` for this process and its children unless the user did; return the directory.

    Returns the directory numba will use (the user's value, the per-user default or the temp fallback).
    If neither the default nor the temp directory is writable the default is still set; numba then
    compiles without caching those functions (or falls back to its own in-tree default).
    """
    chosen = os.environ.get(ENV_VAR, "")
    if not chosen:
        chosen = default_cache_dir()
        if not _usable(chosen):
            fallback = _temp_cache_dir()
            if _usable(fallback):
                chosen = fallback
        os.environ[ENV_VAR] = chosen
    numba_config = sys.modules.get("numba.core.config")
    if numba_config is not None and getattr(numba_config, "CACHE_DIR", None) != chosen:
        # numba was imported before dloctl: it read the environment already; make it read it again.
        numba_config.reload_config()
    return chosen
