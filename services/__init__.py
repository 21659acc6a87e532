"""The d2s2 services: one folder per process, each a console script of the same name."""
