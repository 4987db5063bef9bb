"""Data formats and data sets: binvox, the ShapeNet/R2N2 layout, Pix3D, image folders."""
