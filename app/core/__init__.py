"""Numerical core: numpy/scipy only. Never imports link, store or Qt.

Five packages, each importing only those below it (an import-linter contract):
site > uncertainty > topology > ranging > files.
"""
