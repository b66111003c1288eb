"""Tests of mavlink (a package so its test module names may repeat other folders')."""
