"""Figures (matplotlib, Agg backend); numerical modules never import this package."""
