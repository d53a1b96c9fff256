"""Thin `bpy.types.Operator` classes over the same job functions the batch command uses."""
