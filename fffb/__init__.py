"""fffb: the feedback/feedforward (FB/FF) policy method of Kobayashi & Yoshizawa.

Every module here imports only torch, numpy, tmomentum and the standard library (``fffb/cli.py``,
the command, is the one exception and lives on the top floor). Main names:

- :class:`Agent`: the interface every method and baseline implements.
- :class:`FFFBConfig`: the method's hyperparameters (Table 1) and open-point switches.
- :class:`FFFBAgent`: the method.
- :class:`FlatTDAmsProp`: td-AmsProp (TLaProp with float amsgrad) over a flat buffer.
"""

from fffb import blas

blas.enable()  # before any module here runs a matrix product (fffb.blas)

from fffb.agent import Agent  # noqa: E402
from fffb.config import FFFBConfig  # noqa: E402
from fffb.method import FFFBAgent  # noqa: E402
from fffb.optim import FlatParams, FlatTDAmsProp  # noqa: E402

__all__ = ["Agent", "FFFBAgent", "FFFBConfig", "FlatParams", "FlatTDAmsProp"]
