# The percent-format scripts are run as their paired notebooks (pytest --nbmake), not imported.
collect_ignore_glob = ["*.py"]
