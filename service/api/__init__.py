"""Thin routes: parse and validate, call one domain function, let errors.py shape failures."""
