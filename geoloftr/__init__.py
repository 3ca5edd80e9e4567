"""Geo-LoFTR and LoFTR: models, triplets, supervision, training and shipped weights."""
