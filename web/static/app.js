// Priority Pass: small enhancements only. Every page works without this file.
(function () {
  "use strict";

  // Quote countdown: counts the seconds the server said are left; at zero the buy button is
  // disabled and the "get a new quote" form is shown (the server refuses expired quotes anyway).
  function countdown() {
    var box = document.getElementById("countdown");
    if (!box) return;
    var left = parseInt(box.getAttribute("data-remaining"), 10);
    if (isNaN(left)) return;
    var value = document.getElementById("countdown-value");
    var buy = document.getElementById("buy");
    var expired = document.getElementById("expired");
    var end = Date.now() + left * 1000;
    function fmt(s) { return Math.floor(s / 60) + ":" + String(s % 60).padStart(2, "0"); }
    function tick() {
      var ms = end - Date.now();
      var s = Math.max(0, Math.ceil(ms / 1000));
      if (value) value.textContent = fmt(s);
      box.setAttribute("data-remaining", String(s));
      if (s <= 0) {
        if (buy) buy.disabled = true;
        box.hidden = true;
        if (expired) expired.hidden = false;
        return;
      }
      // Next tick when the shown second changes.
      setTimeout(tick, (ms % 1000 || 1000) + 15);
    }
    tick();
    // Announce only every 30 s to screen readers, not every second.
    box.setAttribute("aria-live", "off");
  }

  // Buy / top-up / cancel buttons: no double submits (the server is idempotent anyway).
  function oneSubmit() {
    document.querySelectorAll("form[method=post]").forEach(function (f) {
      f.addEventListener("submit", function () {
        setTimeout(function () {
          f.querySelectorAll("button[type=submit]").forEach(function (b) { b.disabled = true; });
        }, 0);
      });
    });
  }

  // Live availability on a zone's day: refresh the "n left" cells every 20 s.
  function liveSlots() {
    var table = document.querySelector("table[data-live-slots]");
    if (!table || !window.fetch) return;
    var url = table.getAttribute("data-live-slots");
    function refresh() {
      return fetch(url, { headers: { Accept: "application/json" }, credentials: "same-origin" })
        .then(function (r) { return r.ok ? r.json() : null; })
        .then(function (slots) {
          if (!slots) return;
          var now = Date.now();
          slots.forEach(function (s) {
            var start = new Date(s.start).getTime();
            table.querySelectorAll("tr[data-start]").forEach(function (tr) {
              if (new Date(tr.getAttribute("data-start")).getTime() !== start) return;
              var cell = tr.querySelector(".avail");
              var radio = tr.querySelector("input[type=radio]");
              var over = new Date(s.end).getTime() <= now;
              var on = s.status === "published" && !over && s.available > 0;
              if (cell) {
                cell.setAttribute("data-available", String(s.available));
                cell.textContent = s.status !== "published" ? "Not on sale" : over ? "Over" : s.available > 0 ? s.available + " left" : "Sold out";
              }
              if (radio) {
                if (!on && radio.checked) radio.checked = false;
                radio.disabled = !on;
              }
              tr.classList.toggle("off", !on);
            });
          });
        })
        .catch(function () {});
    }
    setInterval(refresh, 20000);
    document.addEventListener("visibilitychange", function () { if (!document.hidden) refresh(); });
    window.PriorityPass = window.PriorityPass || {};
    window.PriorityPass.refreshSlots = refresh;
  }

  document.addEventListener("DOMContentLoaded", function () {
    countdown();
    oneSubmit();
    liveSlots();
  });
})();
