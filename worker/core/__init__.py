"""The pure numpy core: rig model, transforms, skinning and capsule fitting. No I/O, no pxr."""
