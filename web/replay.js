// An episode replayed in the camera view: the ideal circle (image centre, ra_i) and the actual
// one (the UGVs' centre, ra_a), step by step, as the pilot saw them.

const root = document.querySelector("#replay");
const canvas = document.querySelector("#camera");
const context = canvas.getContext("2d");
const frame = document.querySelector("#frame");
const picker = document.querySelector("#episode");
let timer = null;

function draw(row, step, steps) {
  const [cx, cy, ugvX, ugvY, raI, raA] = row;
  const scale = canvas.width / (2 * cx);
  context.fillStyle = "#1b2a1b";
  context.fillRect(0, 0, canvas.width, canvas.height);
  context.lineWidth = 2;
  context.strokeStyle = "#8fd18f";
  context.beginPath();
  context.arc(cx * scale, cy * scale, raI * scale, 0, 2 * Math.PI);
  context.stroke();
  context.strokeStyle = "#ffb347";
  context.beginPath();
  context.arc(ugvX * scale, ugvY * scale, raA * scale, 0, 2 * Math.PI);
  context.stroke();
  context.fillStyle = "#ffb347";
  context.fillRect(ugvX * scale - 2, ugvY * scale - 2, 4, 4);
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
