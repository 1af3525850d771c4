"""Training the cone detector (``avapp train``); needs the optional ``train`` extra (torch).

``data`` and ``synth`` use numpy and OpenCV only; ``model``, ``train`` and
the command (``cli``) import torch, which nothing outside this package does.
"""
