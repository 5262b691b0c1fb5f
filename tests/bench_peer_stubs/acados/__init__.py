"""Stand-in for comma-deps-acados' ``acados`` module: the paths acados_peer.py reads."""

import os

DIR = os.path.dirname(__file__)
TERA_PATH = DIR
TEMPLATE_DIR = DIR
LIB_DIR = os.path.join(DIR, "lib")  # absent: no library to preload
