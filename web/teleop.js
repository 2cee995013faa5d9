// Teleoperation: the camera view streamed over a WebSocket, the keyboard mapped to the task's
// action table (names from GET /api/v1/tasks), recording and saving.

import { drawCamera } from "/assets/camera.js";

const canvas = document.querySelector("#camera");
const status = document.querySelector("#status");
const readout = document.querySelector("#readout");
const record = document.querySelector("#record");
const save = document.querySelector("#save");
const params = new URLSearchParams(window.location.search);
// ?speed=N runs the simulator N times faster than real time; ?seed=S fixes the episode's world.
const speed = Number(params.get("speed") ?? "1");
const seed = params.has("seed") ? Number(params.get("seed")) : undefined;
// The episode so far (step, radius), for inspection from the console.
window.teleopHistory = [];

const tasks = Object.fromEntries((await (await fetch("/api/v1/tasks")).json()).items.map((t) => [t.name, t]));
const held = new Set();
let task = null;
let recording = false;
let lastAction = null;

const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/v1/teleop`;
let socket = null;
const send = (message) => socket?.readyState === WebSocket.OPEN && socket.send(JSON.stringify(message));

// The API token (when the coordinator has one) travels as a subprotocol, never in the URL.
function hex(text) {
  return Array.from(new TextEncoder().encode(text), (b) => b.toString(16).padStart(2, "0")).join("");
}

function connect() {
  const protocols = ["abs-teleop"];
  const token = document.querySelector("#token").value.trim();
  if (token) protocols.push(`abs-token.${hex(token)}`);
  socket = new WebSocket(url, protocols);
  socket.addEventListener("message", onMessage);
  socket.addEventListener("close", () => { status.textContent = "Disconnected from the coordinator (a token needed, or every session in use?)."; });
  return new Promise((resolve) => socket.addEventListener("open", resolve, { once: true }));
}

function actionName() {
  const fast = held.has("Shift");
  let lateral = "forward";
  if (held.has("ArrowUp")) lateral = "forward";
  if (held.has("ArrowDown")) lateral = "backward";
  if (held.has("ArrowLeft")) lateral = "left";
  if (held.has("ArrowRight")) lateral = "right";
  if (fast) lateral += "-fast";
  let vertical = "hold";
  if (held.has("w")) vertical = "climb";
  if (held.has("s")) vertical = "descend";
  if (task === "fixed-altitude") return lateral;
  if (task === "combined") return `${lateral}-${vertical}`;
  return `${vertical}-forward`;
}

function sendAction() {
  if (!task) return;
  const name = actionName();
  const action = tasks[task].actions.find((a) => a.name === name);
  if (action && action.index !== lastAction) {
    lastAction = action.index;
    send({ type: "action", index: action.index });
  }
}

function draw(frame) {
  const [cx, cy, ugvX, ugvY, raI, raA] = frame.camera;
  drawCamera(canvas, frame.camera, frame.ugvs);
  readout.textContent = `step ${frame.step} / ${frame.horizon} · offset ${(ugvX - cx).toFixed(1)}, ${(ugvY - cy).toFixed(1)} px · radius ${raA.toFixed(1)} of ${raI.toFixed(1)} px` +
    (frame.in_view ? "" : " · a UGV is out of view");
  window.teleopHistory.push({ step: frame.step, radius: raA });
}

function onMessage(event) {
  const message = JSON.parse(event.data);
  if (message.type === "frame") {
    draw(message);
    recording = message.recording;
    record.textContent = recording ? "Stop recording" : "Record";
    record.disabled = message.done;
    save.disabled = message.recorded_steps === 0;
    status.textContent = `${message.task}: ${message.done ? "episode over" : recording ? "recording" : "flying"}; ` +
      `${message.episodes} episode(s), ${message.recorded_steps} step(s) recorded`;
    status.dataset.recordedSteps = message.recorded_steps;
  } else if (message.type === "saved") {
    status.textContent = `Saved as demonstration set ${message.id}: ${message.episodes} episode(s), ${message.steps} steps.`;
    status.dataset.saved = message.id;
    save.disabled = true;
  } else if (message.type === "error") {
    status.textContent = `Error: ${message.detail}`;
  }
}

document.querySelector("#start").addEventListener("click", async () => {
  if (!socket || socket.readyState > WebSocket.OPEN) await connect();
  task = document.querySelector("#task").value;
  lastAction = null;
  window.teleopHistory = [];
  send({ type: "start", task, speed, seed });
  canvas.focus();
});
record.addEventListener("click", () => { send({ type: "record", on: !recording }); canvas.focus(); });
save.addEventListener("click", () => send({ type: "save", name: document.querySelector("#name").value }));

const KEYS = new Set(["ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight", "Shift", "w", "s"]);
window.addEventListener("keydown", (event) => {
  const key = event.key.length === 1 ? event.key.toLowerCase() : event.key;
  if (key === "r" && !event.repeat && task && document.activeElement?.tagName !== "INPUT") {
    send({ type: "record", on: !recording });
    return;
  }
  if (!KEYS.has(key) || document.activeElement?.tagName === "INPUT") return;
  event.preventDefault();
  held.add(key);
  sendAction();
});
window.addEventListener("keyup", (event) => {
  const key = event.key.length === 1 ? event.key.toLowerCase() : event.key;
  held.delete(key);
  sendAction();
});
