"""Helpers every layer above may use: atomic writes, device and backend choice, memory limits, image files.

Nothing here imports another synxray module except :mod:`synxray.kernels`.
"""
