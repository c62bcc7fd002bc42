"""The shipped scenarios and sweep specs, as package data (``carform_mj.scenarios``).

This file only makes the folder a package that :mod:`carform_mj.resources` can find wherever
carform-mj is installed; the scenario scripts beside it are run by path, never imported from here.
"""
