"""Exports of a store to other layouts."""
