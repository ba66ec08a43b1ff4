"""Datasets and data generation: view selection (``view_selection``) and synthetic DTU-format scenes
(``synthetic``). Loaders for real and synthetic scans are added to this package by their issues."""
