<?xml version="1.0" encoding="utf-8"?>
<!-- YCB cracker box as the target with a computer mouse as the trigger (the paper's DenseFusion row).
     Default meshes are posepoison's stand-ins (scenes/standins/; regenerate with
     `python scenes/make_standins.py scenes/standins`). The real scans, paths relative to this file's folder
     (scenes/), with ../shared beside the repository (YCB scan frames, z up, not the YCB-Video/BOP model frames):
       -D target_mesh=../../shared/assets/ycb_003_cracker_box/textured.obj
       -D trigger_mesh=../../shared/assets/6dattack_mouse/mouse.gltf -D trigger_scale=1
     All metres (the mouse stand-in is in millimetres, hence its default scale 0.001; glTF is converted to
     PLY on load).
     obj_ids: target 2 (the cracker box in YCB-Video / BOP ycbv), trigger 22 (outside YCB-Video's 1..21).
     Objects of interest: ids "target" and "trigger"; "table" is the support surface. -->
<scene version="3.0.0">
    <default name="target_mesh" value="standins/cracker_box.obj"/>
    <default name="target_scale" value="1"/>
    <default name="trigger_mesh" value="standins/mouse.ply"/>
    <default name="trigger_scale" value="0.001"/>
    <default name="target_obj_id" value="2"/>
    <default name="trigger_obj_id" value="22"/>
    <default name="trigger_policy" value="table"/>
    <default name="light_radiance" value="18"/>
    <default name="env_radiance" value="0.35"/>
    <default name="env_sampling_weight" value="0"/>

    <integrator type="path">
        <integer name="max_depth" value="10"/>
    </integrator>

    <!-- Default image size and intrinsics (square pixels, as in ycb_banana.xml); the K and size options override
         them. -->
    <sensor type="perspective">
        <float name="fov" value="58.4"/>
        <string name="fov_axis" value="x"/>
        <film type="hdrfilm">
            <integer name="width" value="640"/>
            <integer name="height" value="480"/>
        </film>
    </sensor>

    <shape type="obj" id="target">
        <string name="filename" value="$target_mesh"/>
        <transform name="to_world"><scale value="$target_scale"/></transform>
    </shape>

    <shape type="ply" id="trigger">
        <string name="filename" value="$trigger_mesh"/>
        <transform name="to_world"><scale value="$trigger_scale"/></transform>
    </shape>

    <shape type="rectangle" id="table">
        <transform name="to_world"><scale x="0.9" y="0.9"/></transform>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.35, 0.38, 0.42"/>
            <float name="alpha" value="0.25"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="key_light">
        <transform name="to_world">
            <scale x="0.25" y="0.25"/>
            <rotate x="1" angle="180"/>
            <translate x="0.3" y="-0.4" z="1.4"/>
        </transform>
        <emitter type="area"><rgb name="radiance" value="$light_radiance"/></emitter>
    </shape>

    <!-- A dim constant environment, lit by BSDF samples alone by default (env_sampling_weight 0): over mostly diffuse
         surfaces the cosine-weighted BSDF samples already importance-sample a constant environment, and a light
         sample spent on it (uniform over the sphere) is mostly wasted: 0 reached the error of the earlier 0.1 in a
         half to a seventh of the time (README "Against Blender Cycles"); an equal share made noise tenfold worse
         (../shared/notes/mitsuba-cpu.md). -->
    <emitter type="constant">
        <rgb name="radiance" value="$env_radiance"/>
        <float name="sampling_weight" value="$env_sampling_weight"/>
    </emitter>
</scene>
