// Jobs page: the table follows the catalog without a reload; uploads show their progress.
"use strict";
(function () {
  const table = document.getElementById("jobs");
  const body = table.querySelector("tbody");
  const count = document.getElementById("job-count");

  function cell(row, cls) {
    const td = document.createElement("td");
    if (cls) td.className = cls;
    row.appendChild(td);
    return td;
  }

  function render(j) {
    const tr = document.createElement("tr");
    tr.id = "job-" + j.job_id;
    tr.dataset.state = j.state;
    cell(tr).textContent = j.created_at;
    cell(tr).textContent = j.kind;
    const badge = document.createElement("span");
    badge.className = "badge s-" + j.state;
    badge.textContent = j.state;
    cell(tr, "state").appendChild(badge);
    const stage = cell(tr, "stage");
    const pct = Math.round(j.progress * 100);
    stage.append((j.stage || "") + " ");
    const bar = document.createElement("progress");
    bar.max = 1; bar.value = j.progress; bar.textContent = pct + " %";
    bar.setAttribute("aria-label", "progress of job " + j.job_id.slice(0, 8));
    stage.append(bar, " " + pct + " %");
    const flights = cell(tr, "flights");
    for (const f of j.flights) {
      const a = document.createElement("a");
      a.href = "/flights/" + encodeURIComponent(f); a.textContent = f;
      flights.append(a, " ");
    }
    const msg = cell(tr, "message");
    if (j.error || j.warning) {
      const s = document.createElement("span");
      s.className = j.error ? "error" : "warning";
      s.textContent = j.error || j.warning;
      msg.appendChild(s);
    }
    return tr;
  }

  async function refresh() {
    if (document.hidden) return;  // a tab in the background asks nothing
    const url = "/jobs/live?page=" + table.dataset.page + "&per_page=" + table.dataset.perPage;
    try {
      const r = await fetch(url, {credentials: "same-origin", headers: {Accept: "application/json"}});
      if (r.status === 401) { window.location = "/login?next=/jobs"; return; }
      if (!r.ok) return;
      const data = await r.json();
      body.replaceChildren(...data.rows.map(render));
      count.textContent = data.total + (data.total === 1 ? " job" : " jobs") +
        "; newest first; this table updates by itself.";
    } catch (e) { /* the next poll tries again */ }
  }
  setInterval(refresh, 1000);

  const form = document.getElementById("upload-form");
  if (!form) return;
  const bar = document.getElementById("upload-progress");
  const status = document.getElementById("upload-status");
  form.addEventListener("submit", function (ev) {
    ev.preventDefault();
    const xhr = new XMLHttpRequest();
    xhr.open("POST", form.action);
    xhr.setRequestHeader("X-CSRF-Token", form.elements.csrf.value);
    xhr.setRequestHeader("Accept", "application/json");
    xhr.upload.onprogress = function (e) {
      if (e.lengthComputable) {
        bar.value = Math.round(100 * e.loaded / e.total);
        bar.textContent = bar.value + " %";
        status.textContent = "uploading: " + bar.value + " %";
      }
    };
    xhr.onload = function () {
      let out = {};
      try { out = JSON.parse(xhr.responseText); } catch (e) { out = {}; }
      if (xhr.status === 202) {
        bar.value = 100;
        status.textContent = "uploaded: job " + out.job_id.slice(0, 8) +
          (out.duplicate ? " (these bytes were uploaded before)" : "") +
          (out.new_job ? ", queued" : ", already processed or running");
        status.dataset.jobId = out.job_id;
        refresh();
      } else {
        status.textContent = "upload refused: " + ((out.error && out.error.message) || xhr.statusText);
      }
    };
    xhr.onerror = function () { status.textContent = "upload failed: the connection broke"; };
    status.textContent = "uploading: 0 %";
    xhr.send(new FormData(form));
  });
})();
