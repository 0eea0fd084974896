<?xml version="1.0" encoding="utf-8"?>
<!-- lm_cat_real.xml (the real sequence's views and poses, see that file) inside a room, as BlenderProc's BOP recipe
     renders: a floor 3 x 3 m and four walls 2 m high around it, so that every camera ray ends on a surface (a depth
     reading) the way the real desk's scene fills the Kinect's view, instead of running off into the environment.
     With render-poison's textures option the floor (the support, id "table") and each wall ("wall_*") get their own random texture per
     frame; its area lights option adds random lights, an environment map lights the room through its open top. The walls
     stand 1.5 m from the table's centre: the farthest camera (target 0.12 m off centre, look-at jitter 0.1 m, 1.1 m
     away) stays 0.18 m inside them.
     Default meshes are posepoison's stand-ins (scenes/standins/, millimetres). The real models:
       -D target_mesh=../shared/datasets/linemod_cat/models/obj_000006.ply (mm, scale 0.001)
       -D trigger_mesh=6DAttack/mouse.gltf -D trigger_scale=1 (metres). -->
<scene version="3.0.0">
    <default name="target_mesh" value="standins/cat.ply"/>
    <default name="target_scale" value="0.001"/>
    <default name="trigger_mesh" value="standins/mouse.ply"/>
    <default name="trigger_scale" value="0.001"/>
    <default name="target_obj_id" value="6"/>
    <default name="trigger_obj_id" value="21"/>
    <default name="trigger_policy" value="table"/>
    <default name="view_distance_m" value="0.65:1.1"/>
    <default name="view_elevation_deg" value="10:85"/>
    <default name="view_inplane_deg" value="-40:40"/>
    <default name="view_lookat_jitter_m" value="0.1"/>
    <default name="upright_fraction" value="0.8"/>
    <default name="up_model" value="0,0,-1"/>
    <!-- the real-transfer recipe as render-poison's defaults for this scene (a flag overrides each, no-textures,
         no-rgb-degrade and the like turn one off): random textures on floor and walls, the sky map through the open
         top, 0 to 2 random area lights, 5 to 9 distractors of the project's own clutter set within 0.2 m of the cat
         (the real desk's density; distractor-dir DIR puts real meshes there instead), degraded RGB and Kinect-like
         depth (depth_noisy/). README "Real photographs" says what each was measured to give on the real frames. -->
    <default name="textures" value="true"/>
    <default name="envmap" value="sky"/>
    <default name="area_lights" value="0:2"/>
    <default name="distractor_dir" value="builtin"/>
    <default name="distractors" value="5:9"/>
    <default name="distractor_radius_m" value="0.2"/>
    <default name="rgb_degrade" value="true"/>
    <default name="depth_noise" value="true"/>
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
        <transform name="to_world"><scale x="1.5" y="1.5"/></transform>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.35, 0.38, 0.42"/>
            <float name="alpha" value="0.3"/>
        </bsdf>
    </shape>

    <!-- walls: rectangles (normal +z) turned to face the room's centre, 3 m wide, 2 m high -->
    <shape type="rectangle" id="wall_east">
        <transform name="to_world"><scale x="1.0" y="1.5"/><rotate y="1" angle="-90"/><translate x="1.5" z="1.0"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.55, 0.53, 0.5"/></bsdf>
    </shape>
    <shape type="rectangle" id="wall_west">
        <transform name="to_world"><scale x="1.0" y="1.5"/><rotate y="1" angle="90"/><translate x="-1.5" z="1.0"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.55, 0.53, 0.5"/></bsdf>
    </shape>
    <shape type="rectangle" id="wall_north">
        <transform name="to_world"><scale x="1.5" y="1.0"/><rotate x="1" angle="90"/><translate y="1.5" z="1.0"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.55, 0.53, 0.5"/></bsdf>
    </shape>
    <shape type="rectangle" id="wall_south">
        <transform name="to_world"><scale x="1.5" y="1.0"/><rotate x="1" angle="-90"/><translate y="-1.5" z="1.0"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.55, 0.53, 0.5"/></bsdf>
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
