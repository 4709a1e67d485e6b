"""dm_control's PyMJCF, imported without the renderer's start-up noise.

Importing ``dm_control.mjcf`` loads dm_control's renderer module, which warns
when no display is present; we only build models, so that warning is noise.
"""

import warnings

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from dm_control import mjcf

__all__ = ["mjcf"]
