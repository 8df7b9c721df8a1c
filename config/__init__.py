"""The shipped configuration, installed as the package ``bridge.shipped``.

pyproject.toml maps this folder to ``bridge.shipped`` (setuptools
``package-dir``), so the vehicle and daemon configs, the DBC, the Zenoh json5
files and the systemd unit travel inside the installed distribution and are
found with importlib.resources (``bridge.common.config.CONFIG_DIR``).  An editable
install maps the package to this folder itself.  Nothing here is imported
as ``config``.
"""
