"""The interactive 3D occupancy viewer: one self-contained HTML file per sample (``python -m h3o.view``).

``scene`` turns label grids and cameras into the page's data, ``page`` writes the HTML (three.js and the
page's script are in ``static/``), ``sources`` reads the samples from a checkpoint or from folders.
"""
