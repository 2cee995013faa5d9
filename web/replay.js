// An episode replayed in the camera view: the ideal circle (image centre, ra_i) and the actual
// one (the UGVs' centre, ra_a), step by step, as the pilot saw them.

import { drawCamera } from "/assets/camera.js";

const root = document.querySelector("#replay");
const canvas = document.querySelector("#camera");
const frame = document.querySelector("#frame");
const picker = document.querySelector("#episode");
let timer = null;

function draw(row, step, steps) {
  drawCamera(canvas, row);
  frame.textContent = `step ${step + 1} / ${steps}`;
}

function play(episode) {
  clearInterval(timer);
  const rows = episode.camera;
  if (!rows || !rows.length) {
    frame.textContent = "this episode has no camera rows to replay";
    return;
  }
  let step = 0;
  timer = setInterval(() => {
    draw(rows[step], step, rows.length);
    step += 1;
    if (step >= rows.length) clearInterval(timer);
  }, 50);
}

const response = await fetch(`/api/v1/demonstrations/${root.dataset.id}/episodes`);
const set = await response.json();
set.episodes.forEach((_, index) => {
  const option = document.createElement("option");
  option.value = index;
  option.textContent = `episode ${index + 1}`;
  picker.append(option);
});
picker.addEventListener("change", () => play(set.episodes[Number(picker.value)]));
play(set.episodes[0]);
