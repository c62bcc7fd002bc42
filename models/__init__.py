"""The MJCF models, shipped as package data (``carform_mj.models``); see README.md beside this file.

This file only makes the folder a package that :mod:`carform_mj.resources` can find wherever
carform-mj is installed; it holds no code.
"""
