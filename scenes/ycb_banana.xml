<?xml version="1.0" encoding="utf-8"?>
<!-- posepoison default scene: YCB pitcher base as the target, YCB banana as a real-object trigger (the paper's
     DenseFusion row). By default both are stand-in models made by posepoison (scenes/standins/, regenerate with
     `python scenes/make_standins.py scenes/standins`); the real YCB scans are used with
       -D target_mesh=YCB/019_pitcher_base/google_16k/textured.obj -D trigger_mesh=YCB/011_banana/google_16k/textured.obj
     (metres, like the stand-ins). Objects of interest: ids "target" and "trigger"; "table" is the support surface. -->
<scene version="3.0.0">
    <default name="target_mesh" value="standins/pitcher.obj"/>
    <default name="target_scale" value="1"/>
    <default name="trigger_mesh" value="standins/banana.obj"/>
    <default name="trigger_scale" value="1"/>
    <default name="target_obj_id" value="1"/>
    <default name="trigger_obj_id" value="2"/>
    <default name="trigger_policy" value="table"/>
    <default name="light_radiance" value="18"/>
    <default name="env_radiance" value="0.35"/>
    <default name="env_sampling_weight" value="0"/>

    <integrator type="path">
        <integer name="max_depth" value="10"/>
    </integrator>

    <!-- Default image size and intrinsics (square pixels); the K and size options override them. -->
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

    <shape type="obj" id="trigger">
        <string name="filename" value="$trigger_mesh"/>
        <transform name="to_world"><scale value="$trigger_scale"/></transform>
    </shape>

    <shape type="rectangle" id="table">
        <transform name="to_world"><scale x="0.9" y="0.9"/></transform>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.55, 0.42, 0.30"/>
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
