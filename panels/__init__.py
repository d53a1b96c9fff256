"""Sidebar panels ("AR Scene" tab) in the 3D Viewport and the Clip Editor."""
