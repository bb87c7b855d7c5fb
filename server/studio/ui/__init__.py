"""The viser face of the studio: the shared 3D scene and each browser's panels."""
