"""Motion Mamba Diffusion (MMD) and everything around it that runs without Blender.

Never imports bpy: the Blender extension (mmd_blender/), the CLIs and the tests share this package.
"""
