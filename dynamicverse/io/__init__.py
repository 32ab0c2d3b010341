"""Readers and writers of the DynamicVerse on-disk format."""
