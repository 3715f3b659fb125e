// The 3D view of a fit: the GLB of /qa/files/<job>/<asset>.glb (skinned mesh + capsules bound
// to their joints) in three.js, served from node_modules by capfit serve (no CDN).
// Orbit (drag), zoom (wheel), pan (right drag); pick a clip and scrub or play it.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { el } from "/qa/static/common.js";

const COLOURS = { ok: "#22a040", warning: "#ffaa00", error: "#de1e1e" };
const CAPSULE_OPACITY = 0.5;

/**
 * Build the viewer in ``stage`` (the canvas box) with its controls in ``bar``.
 * Returns an object that the page (and the browser tests) drive:
 * ``{clips, parts, setClip(name|null), setFrame(frame), play(), pause(), select(part),
 *   setBodyMode("xray"|"solid"|"hidden"), state, renders}``.
 */
export async function createViewer(stage, bar, url, { onSelect = () => {}, onStatus = () => {} } = {}) {
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
  renderer.outputColorSpace = THREE.SRGBColorSpace;
  const canvas = renderer.domElement;
  canvas.tabIndex = 0;
  canvas.setAttribute("aria-label", "3D view: drag to orbit, wheel to zoom, right-drag to pan");
  stage.prepend(canvas);
  const tip = el("div", { class: "tip" });
  stage.append(tip);

  const scene = new THREE.Scene();
  scene.background = new THREE.Color("#eef0f2");
  scene.add(new THREE.HemisphereLight(0xffffff, 0x9aa0a8, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 1.8);
  scene.add(sun);
  const camera = new THREE.PerspectiveCamera(35, 1, 0.01, 1000);
  const controls = new OrbitControls(camera, canvas);
  controls.enableDamping = true;
  controls.dampingFactor = 0.15;

  onStatus("loading the 3D model…");
  const gltf = await new GLTFLoader().loadAsync(url);
  const root = gltf.scene;
  scene.add(root);
  const info = root.userData.capfit || {};

  // Body meshes and capsules.
  const bodies = [];
  const capsules = new Map();  // part -> mesh
  root.traverse((obj) => {
    if (!obj.isMesh) return;
    const meta = obj.userData.capfit || obj.parent?.userData.capfit;
    if (meta && meta.part) {
      obj.material = obj.material.clone();
      obj.material.transparent = true;
      obj.material.depthWrite = false;
      obj.material.opacity = CAPSULE_OPACITY;
      obj.material.color = new THREE.Color(COLOURS[meta.severity] || COLOURS.ok);
      obj.material.emissive = new THREE.Color(COLOURS[meta.severity] || COLOURS.ok);
      obj.material.emissiveIntensity = 0.25;
      obj.renderOrder = 2;
      obj.userData.meta = meta;
      capsules.set(meta.part, obj);
    } else {
      obj.material = obj.material.clone();
      obj.renderOrder = 1;
      obj.frustumCulled = false;  // a skinned mesh moves out of its bind-pose bounds
      bodies.push(obj);
    }
  });

  // Frame the bind pose (positions are the bind pose: the GLB's nodes hold it).
  const box = new THREE.Box3();
  for (const body of bodies) {
    body.geometry.computeBoundingBox();
    box.union(body.geometry.boundingBox);
  }
  if (box.isEmpty()) box.setFromObject(root);
  const size = box.getSize(new THREE.Vector3());
  const centre = box.getCenter(new THREE.Vector3());
  const extent = Math.max(size.x, size.y, size.z) || 1;
  const distance = (extent / 2) / Math.tan(THREE.MathUtils.degToRad(camera.fov / 2)) * 1.35;
  camera.near = extent / 500;
  camera.far = extent * 50;
  // A three-quarter view from the front (+Z in glTF): width and depth at once.
  const home = new THREE.Vector3(Math.sin(0.5) * distance, extent * 0.12, Math.cos(0.5) * distance).add(centre);
  camera.position.copy(home);
  camera.updateProjectionMatrix();
  controls.target.copy(centre);
  controls.update();
  sun.position.set(centre.x + extent, centre.y + extent * 2, centre.z + extent * 1.5);
  const grid = new THREE.GridHelper(extent * 2.5, 20, 0xb5bcc5, 0xd5d9de);
  grid.position.set(centre.x, box.min.y, centre.z);
  scene.add(grid);

  // Bind pose of every node the clips move, to come back to it.
  const rest = [];
  root.traverse((obj) => rest.push([obj, obj.position.clone(), obj.quaternion.clone(), obj.scale.clone()]));
  const restorePose = () => {
    for (const [obj, p, q, s] of rest) { obj.position.copy(p); obj.quaternion.copy(q); obj.scale.copy(s); }
  };

  const mixer = new THREE.AnimationMixer(root);
  const clipMeta = new Map((info.clips || []).map((c) => [c.name, c]));
  const clips = gltf.animations.map((clip) => {
    const meta = clip.userData?.capfit || clipMeta.get(clip.name) || {};
    return { name: clip.name, clip, fps: meta.fps || 30, start: meta.start_frame || 0,
      frames: meta.frames || Math.round(clip.duration * (meta.fps || 30)) + 1 };
  });

  const state = { clip: null, frame: 0, time: 0, playing: false, speed: 1, selected: null, body: "xray" };
  let action = null;
  let current = null;
  let dirty = true;
  const viewer = {
    clips: clips.map(({ name, fps, start, frames }) => ({ name, fps, start_frame: start, frames })),
    parts: [...capsules.keys()],
    state, renders: 0, ready: false, canvas,
  };

  // ---- controls bar ----
  const clipSelect = el("select", { "aria-label": "Clip", id: "clip" },
    el("option", { value: "" }, "Bind pose"),
    clips.map((c) => el("option", { value: c.name }, `${c.name} (${c.frames} f @ ${c.fps} fps)`)));
  const playButton = el("button", { id: "play", title: "Play / pause (space)", disabled: true }, "▶ Play");
  const slider = el("input", { type: "range", id: "scrub", min: 0, max: 0, step: 1, value: 0, disabled: true, "aria-label": "Frame" });
  const frameText = el("span", { class: "frame", id: "frame-text" }, "bind pose");
  const speed = el("select", { "aria-label": "Speed", title: "Playback speed" },
    [0.25, 0.5, 1, 2].map((s) => el("option", { value: s, selected: s === 1 }, `${s}×`)));
  const modeButtons = ["xray", "solid", "hidden"].map((mode) => el("button", {
    "data-mode": mode, class: mode === state.body ? "on" : "",
    title: { xray: "See-through mesh: every capsule visible", solid: "Opaque mesh: only what sticks out", hidden: "Capsules only" }[mode],
    onclick: () => viewer.setBodyMode(mode),
  }, { xray: "X-ray", solid: "Solid", hidden: "No mesh" }[mode]));
  const capsToggle = el("label", { class: "small" }, el("input", { type: "checkbox", checked: true, id: "show-capsules" }), " capsules");
  const resetView = el("button", { title: "Back to the three-quarter front view" }, "⟲ Reset view");
  bar.replaceChildren(clipSelect, playButton, slider, frameText, speed, el("span", { class: "seg" }, modeButtons), capsToggle, resetView);
  if (!clips.length) {
    clipSelect.disabled = true;
    clipSelect.firstChild.textContent = "Bind pose (no clips)";
  }

  const legend = el("div", { class: "legend" },
    ["ok", "warning", "error"].map((s) => el("span", {}, el("i", { style: `background:${COLOURS[s]}` }), s)));
  stage.append(legend, el("div", { class: "hint" }, "drag: orbit · wheel: zoom · right-drag: pan · click a capsule"));

  function showFrame() {
    if (!current) {
      frameText.textContent = "bind pose";
      return;
    }
    const frame = current.start + Math.round(state.time * current.fps);
    state.frame = frame;
    slider.value = String(Math.round(state.time * current.fps));
    frameText.textContent = `frame ${frame} · ${state.time.toFixed(2)} / ${current.clip.duration.toFixed(2)} s`;
  }

  viewer.setClip = (name) => {
    mixer.stopAllAction();
    restorePose();
    action = null;
    current = clips.find((c) => c.name === name) || null;
    state.clip = current ? current.name : null;
    state.time = 0;
    clipSelect.value = state.clip || "";
    playButton.disabled = slider.disabled = !current;
    if (current) {
      action = mixer.clipAction(current.clip);
      action.reset();
      action.play();
      slider.max = String(Math.max(0, Math.round(current.clip.duration * current.fps)));
      mixer.setTime(0);
    } else {
      viewer.pause();
      root.updateMatrixWorld(true);
    }
    showFrame();
    dirty = true;
  };
  viewer.setTime = (seconds) => {
    if (!current) return;
    state.time = Math.min(Math.max(seconds, 0), current.clip.duration);
    action.time = state.time;
    mixer.update(0);
    showFrame();
    dirty = true;
  };
  viewer.setFrame = (frame) => {
    if (!current) return;
    viewer.setTime((frame - current.start) / current.fps);
  };
  viewer.play = () => {
    if (!current) return;
    state.playing = true;
    playButton.textContent = "❚❚ Pause";
  };
  viewer.pause = () => {
    state.playing = false;
    playButton.textContent = "▶ Play";
  };
  viewer.select = (part) => {
    state.selected = capsules.has(part) ? part : null;
    for (const [name, mesh] of capsules) {
      const on = name === state.selected;
      mesh.material.opacity = state.selected ? (on ? 0.9 : 0.14) : CAPSULE_OPACITY;
      mesh.material.emissiveIntensity = on ? 0.8 : 0.25;
      mesh.renderOrder = on ? 3 : 2;
    }
    dirty = true;
  };
  viewer.setBodyMode = (mode) => {
    state.body = mode;
    for (const body of bodies) {
      body.visible = mode !== "hidden";
      body.material.transparent = mode === "xray";
      body.material.opacity = mode === "xray" ? 0.45 : 1;
      body.material.color.set(mode === "xray" ? "#8d96a3" : "#c4c8d0");
      body.material.depthWrite = mode !== "xray";
      body.material.needsUpdate = true;
    }
    for (const b of modeButtons) b.classList.toggle("on", b.dataset.mode === mode);
    dirty = true;
  };
  viewer.homeView = () => {
    camera.position.copy(home);
    controls.target.copy(centre);
    controls.update();
    dirty = true;
  };

  clipSelect.addEventListener("change", () => viewer.setClip(clipSelect.value || null));
  playButton.addEventListener("click", () => (state.playing ? viewer.pause() : viewer.play()));
  slider.addEventListener("input", () => { viewer.pause(); viewer.setTime(Number(slider.value) / current.fps); });
  speed.addEventListener("change", () => { state.speed = Number(speed.value); });
  capsToggle.querySelector("input").addEventListener("change", (e) => {
    for (const mesh of capsules.values()) mesh.visible = e.target.checked;
    dirty = true;
  });
  resetView.addEventListener("click", () => viewer.homeView());
  canvas.addEventListener("keydown", (e) => {
    if (!current) return;
    if (e.key === " ") { e.preventDefault(); state.playing ? viewer.pause() : viewer.play(); }
    if (e.key === "ArrowRight") { viewer.pause(); viewer.setTime(state.time + 1 / current.fps); }
    if (e.key === "ArrowLeft") { viewer.pause(); viewer.setTime(state.time - 1 / current.fps); }
  });
  controls.addEventListener("change", () => { dirty = true; });

  // Hover and click on capsules.
  const raycaster = new THREE.Raycaster();
  const pointer = new THREE.Vector2();
  let downAt = null;
  function pick(event) {
    const rect = canvas.getBoundingClientRect();
    pointer.set(((event.clientX - rect.left) / rect.width) * 2 - 1, -((event.clientY - rect.top) / rect.height) * 2 + 1);
    raycaster.setFromCamera(pointer, camera);
    const visible = [...capsules.values()].filter((m) => m.visible);
    const hit = raycaster.intersectObjects(visible, false)[0];
    return hit ? hit.object.userData.meta : null;
  }
  canvas.addEventListener("pointermove", (event) => {
    const meta = pick(event);
    if (!meta) { tip.style.display = "none"; canvas.style.cursor = ""; return; }
    const rect = stage.getBoundingClientRect();
    tip.textContent = `${meta.part} · ${meta.severity} · r ${(meta.radius * (info.meters_per_unit || 1) * 100).toFixed(1)} cm`;
    tip.style.left = `${event.clientX - rect.left + 12}px`;
    tip.style.top = `${event.clientY - rect.top + 12}px`;
    tip.style.display = "block";
    canvas.style.cursor = "pointer";
  });
  canvas.addEventListener("pointerleave", () => { tip.style.display = "none"; });
  canvas.addEventListener("pointerdown", (event) => { downAt = [event.clientX, event.clientY]; });
  canvas.addEventListener("pointerup", (event) => {
    if (!downAt || Math.hypot(event.clientX - downAt[0], event.clientY - downAt[1]) > 4) return;
    const meta = pick(event);
    viewer.select(meta ? meta.part : null);
    onSelect(meta ? meta.part : null);
  });

  // Size and render loop (renders only when something changed).
  function resize() {
    const width = Math.max(stage.clientWidth, 1);
    const height = Math.max(stage.clientHeight, 1);
    renderer.setSize(width, height, false);
    camera.aspect = width / height;
    camera.updateProjectionMatrix();
    dirty = true;
  }
  new ResizeObserver(resize).observe(stage);
  resize();
  let last = performance.now();
  function frame(now) {
    const dt = Math.min(Math.max((now - last) / 1000, 0), 0.25);  // seconds since the last frame
    last = now;
    if (state.playing && current) {
      state.time = (state.time + dt * state.speed) % Math.max(current.clip.duration, 1e-6);
      action.time = state.time;
      mixer.update(0);
      showFrame();
      dirty = true;
    }
    if (controls.update()) dirty = true;
    if (dirty) {
      renderer.render(scene, camera);
      viewer.renders += 1;
      dirty = false;
      if (!viewer.ready) { viewer.ready = true; onStatus(""); }
    }
    requestAnimationFrame(frame);
  }
  viewer.setBodyMode(state.body);
  requestAnimationFrame(frame);
  return viewer;
}
