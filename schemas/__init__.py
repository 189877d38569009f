"""JSON Schemas of pointsss records, installed as package data (pointsss.schemas)."""
