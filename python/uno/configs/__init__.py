"""Training configs shipped with uno (``paper.yaml``, ``small.yaml``); load them with ``uno.train.load_config``."""
