"""Dialogs: the match viewer and the triplet inspector."""
