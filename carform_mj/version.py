"""The package's version, in a module of its own (layer 0) so that any module may record it.

``carform_mj.__version__`` is this one; the modules that write it into their outputs (``runner``,
``sweep.execute``, ``api``, ``cli``) import it from here rather than from the package, whose
``__init__`` sits above them (it loads :mod:`carform_mj.api` on first use).
"""

__version__ = "0.1.0"
