"""The KidMesh network: FEM (residual U-Net), FSM (feature sampling), MDM (mesh deformation)."""
