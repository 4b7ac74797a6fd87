"""Geometry: rigid transforms, conics, circle poses, 3-D circles, averaging."""
