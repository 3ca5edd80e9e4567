"""The relight tests' suns: the sun shading the baked site's ortho (conftest's `relight_site`) and a target
sun higher and from the opposite side, where every shading gradient flips."""

MAP_SUN = (20.0, 45.0)
TARGET_SUN = (40.0, 225.0)
