"""iavca's built-in deformers: ``lbs``, ``dqs``, ``rbf`` and ``lbs+rbf``.

They reach iavca exactly as a third-party plugin does: through the ``iavca`` entry-point
group (see ``plugin.py`` and the project's ``pyproject.toml``).
"""
