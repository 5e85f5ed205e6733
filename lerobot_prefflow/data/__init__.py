"""Preference-pair datasets: the schema `prefflow` trains on and the converter from takeover recordings."""
