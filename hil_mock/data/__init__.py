"""Data files of hil_mock (the default plant file); a package so it is installed."""
