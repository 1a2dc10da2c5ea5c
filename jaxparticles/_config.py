"""`show_config`: the versions, devices and XLA settings a run of jaxparticles uses."""

import os
import platform
import sys

from . import _xla

_DESCRIPTIONS = {
    "set": f"jaxparticles appended {_xla.FLAG} (YNNPACK fusions off) to XLA_FLAGS",
    "user": "XLA_FLAGS already sets the YNNPACK fusion type: kept as given",
    "opted out": "JAXPARTICLES_XLA_DEFAULTS=0: XLA_FLAGS left as given",
    "old jaxlib": "jaxlib older than 0.10: XLA_FLAGS left as given",
    "too late": "JAX had started its backends before jaxparticles was imported: XLA_FLAGS left as given",
}


def show_config(file=None) -> str:
    """Print (to `file`, default `sys.stdout`) and return what this process runs with: the
    versions of Python, jaxparticles, JAX, jaxlib, diffrax, equinox and optax, the default
    backend and its devices, whether float64 is on, `XLA_FLAGS`, and what jaxparticles did to it
    at import (set with `JAXPARTICLES_XLA_DEFAULTS=0` to leave `XLA_FLAGS` alone)."""
    import diffrax
    import equinox
    import jax
    import jaxlib
    import optax

    from . import __version__

    lines = [
        f"python        {platform.python_version()}",
        f"jaxparticles  {__version__}",
        f"jax           {jax.__version__} (jaxlib {jaxlib.__version__})",
        f"diffrax       {diffrax.__version__}, equinox {equinox.__version__}, optax {optax.__version__}",
        f"backend       {jax.default_backend()}: {', '.join(str(d) for d in jax.devices())}",
        f"float64       {'on' if jax.config.read('jax_enable_x64') else 'off'}",
        f"XLA_FLAGS     {os.environ.get('XLA_FLAGS', '')!r}",
        f"XLA defaults  {_xla.STATUS}: {_DESCRIPTIONS.get(_xla.STATUS, '')}",
    ]
    text = "\n".join(lines)
    print(text, file=sys.stdout if file is None else file)
    return text
