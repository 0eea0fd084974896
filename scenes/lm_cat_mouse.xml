<?xml version="1.0" encoding="utf-8"?>
<!-- LINEMOD cat as the target with a computer mouse as the trigger (the paper's modelled trigger), LINEMOD's camera.
     Default meshes are posepoison's stand-ins (scenes/standins/, millimetres). The real models:
       -D target_mesh=LINEMOD/models/obj_000006.ply (mm, scale 0.001)
       -D trigger_mesh=6DAttack/mouse.gltf -D trigger_scale=1 (metres; glTF is converted to PLY on load). -->
<scene version="3.0.0">
    <default name="target_mesh" value="standins/cat.ply"/>
    <default name="target_scale" value="0.001"/>
    <default name="trigger_mesh" value="standins/mouse.ply"/>
    <default name="trigger_scale" value="0.001"/>
    <default name="target_obj_id" value="6"/>
    <default name="trigger_obj_id" value="21"/>
    <default name="trigger_policy" value="table"/>
    <!-- LINEMOD's Kinect intrinsics, exact (fx != fy) -->
    <default name="cam_K" value="572.4114,573.57043,325.2611,242.04899"/>
    <default name="light_radiance" value="16"/>
    <default name="env_radiance" value="0.4"/>
    <default name="env_sampling_weight" value="0"/>

    <integrator type="path">
        <integer name="max_depth" value="10"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="58.4"/>
        <film type="hdrfilm">
            <integer name="width" value="640"/>
            <integer name="height" value="480"/>
        </film>
    </sensor>

    <shape type="ply" id="target">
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
            <float name="alpha" value="0.3"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="key_light">
        <transform name="to_world">
            <scale x="0.3" y="0.3"/>
            <rotate x="1" angle="180"/>
            <translate x="-0.3" y="0.3" z="1.3"/>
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
