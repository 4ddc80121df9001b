"""The persistent compilation cache: XLA programs compiled by one run are kept on disk and
loaded by the next, so that a repeated command starts in seconds instead of recompiling.

`pwapv.cli.main` turns it on for the commands that run JAX (`--no-cache` turns it off);
notebooks and scripts call `enable_compilation_cache()`. Importing `pwapv` changes nothing.
The folder is `<root>/<jax and jaxlib versions, platform>`, where `<root>` is
`$PWAPV_CACHE_DIR` or the user's cache folder (`platformdirs.user_cache_dir("pwapv")`, which
honours `XDG_CACHE_HOME`); JAX's own `JAX_COMPILATION_CACHE_DIR`, when set and
`$PWAPV_CACHE_DIR` is not, is used as it is. JAX's cache key already covers the program, the
flags and the device kind; the versioned subfolder keeps the files of one JAX release
together, so that an old release's can be deleted at once.
"""

from __future__ import annotations

import os
import re
import tempfile
import warnings
from pathlib import Path

from ._console import PwapvWarning


ENV_DIR = "PWAPV_CACHE_DIR"
JAX_ENV_DIR = "JAX_COMPILATION_CACHE_DIR"
JAX_ENV_MIN_TIME = "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"
# Every program is stored (JAX's default keeps only those over 1 s). Loading one from the
# cache takes about a millisecond; the one-operation programs of eager array code take 10 to
# 100 ms each to compile on a loaded 2-core machine, and with a threshold in between, a
# program that compiled just under it in one run and just over it in the next was stored,
# and compiled, again.
MIN_COMPILE_TIME_S = 0.0


class CacheWarning(PwapvWarning):
    """The compilation cache could not be used; the run goes on without it."""


def default_root() -> Path:
    """The folder that holds the cache folders: `$PWAPV_CACHE_DIR`, else the user's cache
    folder for pwapv (`platformdirs.user_cache_dir("pwapv")`)."""
    env = os.environ.get(ENV_DIR, "").strip()
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("pwapv"))


def _platform_tag() -> str:
    """Which backend JAX will run, read without starting it (a started CPU backend could no
    longer be split into devices): the first of `jax_platforms` when set, else the installed
    PJRT plugins (e.g. a CUDA plugin), else "cpu"."""
    import jax

    chosen = (jax.config.jax_platforms or "").split(",")[0].strip()
    if chosen:
        return chosen
    from importlib.metadata import entry_points

    plugins = {ep.value.rsplit(".", 1)[-1] for ep in entry_points(group="jax_plugins")}
    try:
        import pkgutil

        import jax_plugins

        plugins |= {name for _, name, _ in pkgutil.iter_modules(jax_plugins.__path__)}
    except ImportError:
        pass
    return "+".join(sorted(plugins)) or "cpu"


def cache_folder(root: str | os.PathLike | None = None) -> Path:
    """The cache folder of this JAX installation under `root` (default: `default_root()`):
    `<root>/xla-jax<version>-jaxlib<version>-<platform>`."""
    import jax
    import jaxlib

    name = f"xla-jax{jax.__version__}-jaxlib{jaxlib.__version__}-{_platform_tag()}"
    return Path(default_root() if root is None else root) / re.sub(r"[^\w.+-]", "_", name)


def _writable(folder: Path) -> str | None:
    """None when `folder` exists (created if needed) and takes a file; else why not."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-test-"):
            pass
    except OSError as err:
        return err.strerror or type(err).__name__
    return None


def use_cache_folder(folder: str | os.PathLike | None) -> None:
    """Point JAX at `folder` as it is (None: no persistent cache), with pwapv's threshold
    (`MIN_COMPILE_TIME_S`) unless `JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS` sets one.
    Takes effect for the next compilation, also after others were compiled."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    if folder is not None and JAX_ENV_MIN_TIME not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    new = None if folder is None else str(folder)
    if (new != jax.config.jax_compilation_cache_dir
            or jax.config.jax_enable_compilation_cache != (new is not None)):
        jax.config.update("jax_compilation_cache_dir", new)
        jax.config.update("jax_enable_compilation_cache", new is not None)
        # JAX opens its cache once, at the first compilation: forget it, so a process that
        # compiled before (a notebook, a test session) uses the new folder from now on.
        compilation_cache.reset_cache()


def active_cache_folder() -> str | None:
    """The folder JAX's persistent cache uses now, or None when it is off."""
    import jax

    if not jax.config.jax_enable_compilation_cache:
        return None
    return jax.config.jax_compilation_cache_dir or None


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Keep JAX's compiled programs on disk, so the next process loads them instead of
    compiling them again (`pwapv`'s commands do this unless given `--no-cache`).

    **Arguments:** `path`: the root folder; the cache goes into its subfolder named after
    the JAX and jaxlib versions and the platform. Default: `$PWAPV_CACHE_DIR`; else JAX's
    own `JAX_COMPILATION_CACHE_DIR`, used as it is; else the user's cache folder
    (`platformdirs.user_cache_dir("pwapv")`, e.g. `~/.cache/pwapv`).

    **Returns:** the folder in use, or None when it cannot be created or written: then a
    one-line `CacheWarning` says why and JAX runs without a persistent cache.
    """
    if path is None and not os.environ.get(ENV_DIR, "").strip() and os.environ.get(JAX_ENV_DIR):
        folder = Path(os.environ[JAX_ENV_DIR]).expanduser()
    else:
        folder = cache_folder(path)
    why = _writable(folder)
    if why is not None:
        warnings.warn(f"the compilation cache folder '{folder}' cannot be written ({why}); "
                      f"running without it (set {ENV_DIR} to a writable folder, or "
                      f"pass --no-cache)", CacheWarning, stacklevel=2)
        use_cache_folder(None)
        return None
    use_cache_folder(folder)
    return folder


def disable_compilation_cache() -> None:
    """Run without the persistent compilation cache (also when `JAX_COMPILATION_CACHE_DIR`
    is set): every program is compiled, nothing is written."""
    use_cache_folder(None)
