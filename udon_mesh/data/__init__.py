"""RGB-D datasets behind one interface (:class:`udon_mesh.data.frame.RGBDDataset`)."""
