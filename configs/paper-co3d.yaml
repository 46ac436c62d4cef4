# The paper's protocol, CO3D preset: as Tanks and Temples (window iterations differ once the window lands).
base: paper-tanks
